"""The tube model: the wall that was passed, as a radius over an (s, clock angle) grid.

Each cell's radius is where a ray from the centreline, in the cell's direction of the normal
plane, first meets the reconstructed surface; cells whose ray meets nothing plausible (the wall
there was never reconstructed: behind a fold, outside every view) take the radius inpainted
from their neighbours, so the tube is closed over the explored length and its blind spots have
a place and an area.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endomd_batch.coverage.centreline import Centreline

# a radial ray that meets the surface beyond this multiple of the median wall radius went out
# through a hole of the reconstruction: the cell's wall is unknown
FAR_WALL = 2.0


@dataclass(frozen=True)
class TubeGrid:
    """The unrolled wall: cell centres at arc lengths `s` and clock angles `angle_deg`."""

    s: np.ndarray  # (S,) mm
    angle_deg: np.ndarray  # (A,)
    radius: np.ndarray  # (S, A) mm
    measured: np.ndarray  # (S, A) bool: the radius came from the reconstructed surface
    points: np.ndarray  # (S, A, 3) wall point at each cell centre, map frame mm
    area: np.ndarray  # (S, A) mm² of wall each cell stands for

    @property
    def cell_mm(self) -> float:
        return float(self.s[1] - self.s[0]) if len(self.s) > 1 else 1.0

    @property
    def cell_deg(self) -> float:
        return 360.0 / len(self.angle_deg)

    def cell_of(self, s: np.ndarray, angle_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
        return cell_index(s, angle_deg, float(self.s[0]), self.cell_mm, self.cell_deg,
                          len(self.s), len(self.angle_deg))


def cell_index(s: np.ndarray, angle_deg: np.ndarray, s_first: float, cell_mm: float,
               cell_deg: float, n_rows: int, n_cols: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, column, inside) of tube coordinates on a grid whose first row is centred at
    `s_first`; rows outside the explored length are clipped and flagged False in `inside`."""
    row = np.floor((np.asarray(s) - s_first) / cell_mm + 0.5).astype(np.int64)
    col = np.floor(np.asarray(angle_deg) / cell_deg).astype(np.int64) % n_cols
    inside = (row >= 0) & (row < n_rows)
    return np.clip(row, 0, n_rows - 1), col, inside


def ring_directions(line: Centreline, s: np.ndarray, angle_deg: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(centre (S, 3), unit directions (S, A, 3)) of the radial rays of the grid."""
    c, n, b = line.at(s)
    a = np.radians(angle_deg)
    d = np.cos(a)[None, :, None] * n[:, None, :] + np.sin(a)[None, :, None] * b[:, None, :]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return c, d


def build_tube(scene, line: Centreline, s_lo: float, s_hi: float, cell_mm: float,
               n_angles: int) -> TubeGrid:
    """The tube over [s_lo, s_hi] from the reconstructed surface in `scene` (an open3d
    RaycastingScene of mesh.ply)."""
    import open3d as o3d

    n_rows = max(int(np.floor((s_hi - s_lo) / cell_mm)), 2)  # two rings: a tube with faces
    s = s_lo + (np.arange(n_rows) + 0.5) * cell_mm
    angle = (np.arange(n_angles) + 0.5) * (360.0 / n_angles)
    c, d = ring_directions(line, s, angle)
    rays = np.concatenate([np.broadcast_to(c[:, None, :], d.shape), d], axis=-1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))
    t = hit["t_hit"].numpy().reshape(n_rows, n_angles).astype(np.float64)
    ok = np.isfinite(t)
    if ok.any():
        ok &= t <= FAR_WALL * float(np.median(t[ok]))
        radius = inpaint_radius(np.where(ok, t, 0.0), ok)
    else:  # no wall around the path at all (a few frames looking far ahead): the surface's
        # distance from the path stands for the radius, so the blind tube still has an area
        near = scene.compute_distance(o3d.core.Tensor(c.astype(np.float32))).numpy()
        radius = np.repeat(near.astype(np.float64)[:, None], n_angles, axis=1)
    points = c[:, None, :] + radius[..., None] * d
    return TubeGrid(s=s, angle_deg=angle, radius=radius, measured=ok, points=points,
                    area=cell_areas(points))


def inpaint_radius(radius: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown cells from their neighbours (OpenCV Telea inpainting), periodic in angle;
    at least one cell must be known."""
    if known.all():
        return radius.copy()
    a = radius.shape[1]
    pad = a // 2  # wrap the angle: a hole across 0° sees both of its sides
    img = np.concatenate([radius[:, -pad:], radius, radius[:, :pad]], axis=1).astype(np.float32)
    holes = ~np.concatenate([known[:, -pad:], known, known[:, :pad]], axis=1)
    # rows with no known cell at all take the nearest known row first (Telea fills by distance
    # and would smear one edge value across them)
    rows_known = known.any(axis=1)
    if not rows_known.all():
        idx = np.flatnonzero(rows_known)
        near = idx[np.abs(np.arange(len(rows_known))[:, None] - idx[None, :]).argmin(axis=1)]
        med = np.array([np.median(radius[i][known[i]]) for i in range(len(radius))
                        if rows_known[i]])
        fill_row = med[np.searchsorted(idx, near)]
        empty = ~rows_known
        img[empty] = fill_row[empty, None]
        holes[empty] = False
    out = cv2.inpaint(img, holes.astype(np.uint8), 3.0, cv2.INPAINT_TELEA)
    return out[:, pad:pad + a].astype(np.float64)


def cell_areas(points: np.ndarray) -> np.ndarray:
    """(S, A) mm² of the wall surface at each cell: |∂P/∂s × ∂P/∂θ| per unit cell, from central
    differences (periodic in angle, one-sided at the ends)."""
    d_s = np.gradient(points, axis=0) if len(points) > 1 else np.zeros_like(points)
    d_a = 0.5 * (np.roll(points, -1, axis=1) - np.roll(points, 1, axis=1))
    return np.linalg.norm(np.cross(d_s, d_a), axis=-1)


def tube_triangles(n_rows: int, n_angles: int) -> np.ndarray:
    """(F, 3) int32 triangles over the cell-centre grid, closed in angle, wound so the normal
    points into the lumen for a counter-clockwise angle."""
    i, j = np.meshgrid(np.arange(n_rows - 1), np.arange(n_angles), indexing="ij")
    j1 = (j + 1) % n_angles
    a = i * n_angles + j
    b = i * n_angles + j1
    c = (i + 1) * n_angles + j
    d = (i + 1) * n_angles + j1
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                           np.stack([b, c, d], -1).reshape(-1, 3)]).astype(np.int32)
