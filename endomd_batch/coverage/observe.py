"""What the recording observed: the tube cells where the primary rays of reliable frames met the
wall.

A usable pixel's ray meets the wall where the frame's own depth says (the measurement of that
very ray), and where the frame has no depth, where the ray first hits the reconstructed mesh.
The mesh alone would misstate both edges of a blind spot: fusion keeps only well-covered
surface of the keyframes, so wall seen at grazing angles (past a fold's crest, at the rim of the
first views) is missing from it, and its smoothing rounds a thin crest over the hidden side.
Only gate-open frames observe (a flush or a frame tracked blind shows nothing of the wall, or
shows it at an unknown pose), only pixels inside the scope's view (the black corners record no
light), and no pixel whose final transient mask calls a lens artefact there.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from endomd_batch.coverage.centreline import Centreline
from endomd_batch.coverage.tube import TubeGrid
from endomd_batch.geometry.pinhole import intrinsics_entries, pixel_grid, rays


@dataclass(frozen=True)
class FrameRays:
    """One frame's usable primary rays, in its camera frame: those with a measured depth as the
    points where they met the wall, the others as rays to meet the mesh with."""

    c2w: np.ndarray  # (4, 4) map frame, mm
    points: np.ndarray  # (N, 3)
    rays: np.ndarray  # (M, 3)


def camera_rays(K: np.ndarray, width: int, height: int, stride: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """((P, 3) camera-frame rays (z = 1), (P,) flat pixel index) of every `stride`-th pixel."""
    v, u = pixel_grid(height, width)
    v, u = v[::stride, ::stride], u[::stride, ::stride]
    fx, fy, cx, cy = intrinsics_entries(K)
    r = rays(u.astype(np.float64), v.astype(np.float64), fx, fy, cx, cy).reshape(-1, 3)
    return r, (v * width + u).reshape(-1)


def store_rays(cam: np.ndarray, flat: np.ndarray, usable: np.ndarray,
               depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(points, rays) of the usable sampled pixels (`camera_rays`) of a store frame: a pixel
    with depth (> 0) gives its point, one without its ray."""
    keep = usable.reshape(-1)[flat]
    r = cam[keep]
    z = depth.reshape(-1)[flat][keep] if depth is not None else np.zeros(len(r))
    has = z > 0
    return r[has] * z[has, None], r[~has]


def observed_cells(scene, grid: TubeGrid, line: Centreline, views: Iterable[FrameRays],
                   wall_band: float, subcells: int = 1) -> np.ndarray:
    """(S, A) bool: cells where usable primary rays of the views met the wall — a ray's
    measured point, or else its first hit on the mesh in `scene` — at a distance from the
    centreline within `wall_band` × the cell's radius (a floater inside the lumen, a spurious
    depth near the lens or the far side of an overhang is not the wall the cell stands for), in
    at least half of the cell's `subcells` × `subcells` parts (1: anywhere in the cell)."""
    import open3d as o3d

    k = int(subcells)
    seen = np.zeros((grid.radius.shape[0] * k, grid.radius.shape[1] * k), bool)
    for view in views:
        pts = [view.points]
        if len(view.rays):
            d = view.rays
            r6 = np.empty((len(d), 6), np.float32)
            r6[:, :3] = view.c2w[:3, 3]
            r6[:, 3:] = d @ view.c2w[:3, :3].T  # same length: t is the camera ray's parameter
            t = scene.cast_rays(o3d.core.Tensor(r6))["t_hit"].numpy()
            hit = np.isfinite(t)
            pts.append(d[hit] * t[hit, None])
        cam_pts = np.concatenate(pts)
        if not len(cam_pts):
            continue
        world = cam_pts @ view.c2w[:3, :3].T + view.c2w[:3, 3]
        s, angle, rho = line.locate(world)
        row, col, inside = grid.cell_of(s, angle)
        r = grid.radius[row, col]
        ok = inside & (np.abs(rho - r) <= wall_band * r)
        # the part of the cell: the offset from the cell's start, in parts of the cell
        fr = np.clip(((s - grid.s[0]) / grid.cell_mm + 0.5 - row) * k, 0, k - 1).astype(np.int64)
        fc = np.clip((angle / grid.cell_deg - col) * k, 0, k - 1).astype(np.int64)
        seen[row[ok] * k + fr[ok], col[ok] * k + fc[ok]] = True
    parts = seen.reshape(grid.radius.shape[0], k, grid.radius.shape[1], k).sum(axis=(1, 3))
    return parts * 2 >= k * k
