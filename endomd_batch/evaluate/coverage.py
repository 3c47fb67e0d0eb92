"""Coverage against ground truth: a coverage mesh in C3VDv2's convention (the dataset's own, kept
by ingest, or the generator's clear-lens one), brought into the map frame by the trajectory's
Umeyama alignment and laid on the tool's unrolled grid over the explored length.

Reported per truth: the fraction's error, the IoU of the blind cells, the recall of true holes
≥ `HOLE_MM2` (found when a listed predicted hole overlaps it) and the predicted holes of that
size that overlap no true blind cell, per 100 mm of colon.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from endomd_batch.coverage.compute import centreline_of, recorded_grid
from endomd_batch.coverage.holes import find_holes
from endomd_batch.coverage.obj_io import read_coverage_obj
from endomd_batch.errors import InputError

HOLE_MM2 = 10.0
FAR_FACE = 2.5  # true faces farther from the centreline than this × the median wall radius
# belong to another part of the colon


def _unavailable(reason: str) -> dict:
    return {"available": False, "reason": reason}


def truth_on_grid(doc: dict, truth: Path, map_from_world: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """(true wall area per cell, its observed part, true fraction over the explored length)."""
    line = centreline_of(doc)
    grid = recorded_grid(doc)
    v, f, obs = read_coverage_obj(truth)
    v = v @ map_from_world[:3, :3].T + map_from_world[:3, 3]
    tri = v[f]
    face_area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                     axis=1)
    s, angle, rho = line.locate(tri.mean(axis=1))
    row, col, inside = grid.cell_of(s, angle)
    keep = inside & (rho <= FAR_FACE * float(doc["median_radius_mm"]))
    a, o = face_area[keep], obs[keep]
    cell = row[keep] * grid.observed.shape[1] + col[keep]
    n = grid.observed.size
    true_area = np.bincount(cell, a, minlength=n).reshape(grid.observed.shape)
    true_seen = np.bincount(cell, a * o, minlength=n).reshape(grid.observed.shape)
    total = float(a.sum())
    return true_area, true_seen, float((a * o).sum() / total) if total > 0 else float("nan")


def truly_blind(true_area: np.ndarray, true_seen: np.ndarray) -> np.ndarray:
    """Cells with true wall of which less than half was seen."""
    return (true_area > 0) & (true_seen < 0.5 * true_area)


def compare(doc: dict, truth: Path, map_from_world: np.ndarray) -> dict:
    """The figures of one coverage against one ground-truth coverage mesh."""
    grid = recorded_grid(doc)
    labels = grid.labels
    true_area, true_seen, true_fraction = truth_on_grid(doc, truth, map_from_world)
    have = true_area > 0
    true_blind = truly_blind(true_area, true_seen)
    pred_blind = have & ~grid.observed
    union = int((true_blind | pred_blind).sum())
    iou = float((true_blind & pred_blind).sum() / union) if union else 1.0
    true_labels, true_holes = find_holes(true_blind, true_area, grid.s, grid.angle_deg,
                                         HOLE_MM2)
    found = sum(bool((labels[true_labels == h.label] > 0).any()) for h in true_holes)
    big = [h for h in doc["holes"] if h["area_mm2"] >= HOLE_MM2]
    false = sum(not bool(true_blind[labels == h["id"]].any()) for h in big)
    length = float(doc["explored_length_mm"])
    return {
        "available": True,
        "truth": truth.name,  # a file name: an absolute path would differ between output roots
        "fraction_true": round(true_fraction, 6),
        "fraction_error": round(float(doc["fraction"]) - true_fraction, 6),
        "blind_iou": round(iou, 6),
        "true_holes": len(true_holes),
        "holes_found": found,
        "hole_recall": round(found / len(true_holes), 6) if true_holes else None,
        "false_holes": false,
        "false_holes_per_100mm": round(100.0 * false / length, 4) if length > 0 else None,
        "hole_min_mm2": HOLE_MM2,
        "cells_with_truth": round(float(have.mean()), 6),
    }


def coverage_metrics(coverage_json: Path, truths: list[tuple[str, Path]],
                     map_from_world: np.ndarray | None) -> dict:
    """metrics.json's `coverage`: the stage's figures and, per truth present, the comparison."""
    if not coverage_json.is_file():
        return _unavailable("no coverage.json (coverage stage not run, disabled or failed)")
    try:
        doc = json.loads(coverage_json.read_text())
    except (OSError, ValueError):
        raise InputError("not a readable JSON file", coverage_json) from None
    out = {"available": True}
    out.update({k: doc[k] for k in ("fraction", "explored_length_mm", "wall_area_mm2",
                                    "observed_area_mm2", "measured_fraction", "median_radius_mm",
                                    "frames_used", "n_holes", "holes")})
    for name, path in truths:
        if not path.is_file():
            continue
        if map_from_world is None:
            out[f"vs_{name}"] = _unavailable("no ground-truth trajectory to align the truth by")
            continue
        out[f"vs_{name}"] = compare(doc, path, map_from_world)
    return out
