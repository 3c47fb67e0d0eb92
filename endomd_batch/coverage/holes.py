"""Blind spots: connected unobserved cells of the unrolled tube (8-connected, periodic in
clock angle), each with its area, position and the frames nearest to it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Hole:
    """One blind spot; `label` is its value in the label grid."""

    label: int
    area_mm2: float
    s_mm: float  # area-weighted centre along the centreline
    s_range_mm: tuple[float, float]
    angle_deg: float  # circular mean clock angle
    n_cells: int

    def as_dict(self) -> dict:
        return {"id": self.label, "area_mm2": round(self.area_mm2, 3), "s_mm": round(self.s_mm, 2),
                "s_range_mm": [round(self.s_range_mm[0], 2), round(self.s_range_mm[1], 2)],
                "clock_deg": round(self.angle_deg, 1), "cells": self.n_cells}


def label_blind(blind: np.ndarray) -> np.ndarray:
    """(S, A) int32 labels 1… of the 8-connected components of `blind`, joined across the
    0°/360° seam; 0 outside them."""
    n, lab = cv2.connectedComponents(blind.astype(np.uint8), connectivity=8)
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    rows, a = blind.shape
    for r in np.flatnonzero(blind[:, a - 1]):  # column A-1 touches column 0 in rows r-1…r+1
        for rr in range(max(r - 1, 0), min(r + 2, rows)):
            if blind[rr, 0]:
                x, y = root(lab[r, a - 1]), root(lab[rr, 0])
                parent[max(x, y)] = min(x, y)
    roots = np.array([root(i) for i in range(n)])
    # consecutive numbers, background (label 0, its own root) staying 0
    return np.unique(roots, return_inverse=True)[1][lab].astype(np.int32)


def find_holes(blind: np.ndarray, area: np.ndarray, s: np.ndarray, angle_deg: np.ndarray,
               min_area_mm2: float) -> tuple[np.ndarray, list[Hole]]:
    """(labels, holes ≥ min_area_mm2 largest first) of the blind cells; labels of smaller
    components are cleared, and the kept holes are renumbered 1… by area."""
    lab = label_blind(blind)
    holes: list[Hole] = []
    theta = np.radians(angle_deg)
    for k in range(1, int(lab.max()) + 1):
        cells = lab == k
        w = area[cells]
        tot = float(w.sum())
        if tot < min_area_mm2 or tot <= 0:
            continue
        rows, cols = np.nonzero(cells)
        mean_angle = np.degrees(np.arctan2((w * np.sin(theta[cols])).sum(),
                                           (w * np.cos(theta[cols])).sum())) % 360.0
        holes.append(Hole(k, tot, float((w * s[rows]).sum() / tot),
                          (float(s[rows].min()), float(s[rows].max())), float(mean_angle),
                          int(cells.sum())))
    holes.sort(key=lambda h: (-h.area_mm2, h.label))
    out = np.zeros_like(lab)
    kept = []
    for i, h in enumerate(holes, 1):
        out[lab == h.label] = i
        kept.append(Hole(i, h.area_mm2, h.s_mm, h.s_range_mm, h.angle_deg, h.n_cells))
    return out, kept


def nearest_frames(s_hole: tuple[float, float], s_cam: np.ndarray, frames: np.ndarray,
                   ) -> tuple[int, int] | None:
    """First and last frame whose camera stood within the hole's span along the centreline, or
    else the frame nearest to it."""
    if len(frames) == 0:
        return None
    inside = (s_cam >= s_hole[0]) & (s_cam <= s_hole[1])
    if inside.any():
        f = frames[inside]
        return int(f.min()), int(f.max())
    mid = 0.5 * (s_hole[0] + s_hole[1])
    i = int(np.argmin(np.abs(s_cam - mid)))
    return int(frames[i]), int(frames[i])
