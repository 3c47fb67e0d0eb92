"""The recording's own view: every source pixel's depth through the omni camera.

The frame store keeps the largest pinhole view inside the scope's image; the rim of the
recorded octagon (up to the black corners) is cut away, and with it wall the scope did show —
the rim of the first views, the far slope of a fold seen at a grazing angle. When the source
sequence is still where the store says it came from, coverage takes each frame's depth from the
source through the omni model it was recorded with, so "observed" means what the recording
showed; lens masks (made in the store's view) apply where that view reaches.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomd_batch.data import c3vd
from endomd_batch.data.omni import OmniIntrinsics, unproject
from endomd_batch.errors import InputError
from endomd_batch.geometry.pinhole import intrinsics_entries


@dataclass(frozen=True)
class SourceCamera:
    """Where the source frames are and how their pixels map to camera rays."""

    files: c3vd.SequenceFiles
    rays: np.ndarray  # (P, 3) omni rays of the sampled source pixels, z = poly(ρ)
    flat: np.ndarray  # (P,) their flat index in the source image
    width: int
    height: int
    mm_per_code: float


def source_camera(store, pixel_stride: int) -> SourceCamera | None:
    """The source view of `store`, sampled as densely as `pixel_stride` samples the store's
    view; None when the source is gone, not a readable sequence or lacks the omni intrinsics."""
    a = store.attrs
    params = a.get("ingest_params") or {}
    intr_d, size, src = params.get("intrinsics"), a.get("source_size"), a.get("source_path")
    if not (isinstance(intr_d, dict) and size and src and Path(src).is_dir()):
        return None
    try:
        files = c3vd.discover_sequence(Path(src))
    except InputError:
        return None
    if not all(int(f) in files.depth for f in store.frame_index):
        return None
    w, h = int(size[0]), int(size[1])
    intr = OmniIntrinsics(**intr_d)
    if (intr.width, intr.height) != (w, h):
        intr = intr.scaled(w, h)
    stride = max(1, int(round(pixel_stride * w / store.width)))
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    rays = unproject(intr, u, v).reshape(-1, 3)
    ahead = rays[:, 2] > 0
    flat = (v * w + u).reshape(-1)[ahead]
    depth_max = float((params.get("settings") or {}).get("depth_max_mm", 100.0))
    return SourceCamera(files, rays[ahead], flat, w, h, c3vd.depth_mm_per_code(depth_max))


def source_points(cam: SourceCamera, frame: int, K: np.ndarray, mask_ok: np.ndarray | None
                  ) -> np.ndarray:
    """(N, 3) camera-frame points of frame `frame`'s valid source depth; where a point falls in
    the store's view (K, mask_ok's shape) it is kept only if `mask_ok` is True there."""
    path = cam.files.depth[frame]
    code = c3vd.decode_depth_raw(c3vd.read_bytes(path), path)
    if code.shape != (cam.height, cam.width):
        raise InputError(f"depth is {code.shape[1]}x{code.shape[0]}, the store was made from "
                         f"{cam.width}x{cam.height}", path)
    c = code.reshape(-1)[cam.flat]
    ok = (c > 0) & (c < c3vd.DEPTH_CODE_CLIPPED)
    rays = cam.rays[ok]
    pts = rays * (c[ok].astype(np.float64) * cam.mm_per_code / rays[:, 2])[:, None]
    if mask_ok is not None and len(pts):
        fx, fy, cx, cy = intrinsics_entries(K)
        u = np.rint(fx * pts[:, 0] / pts[:, 2] + cx).astype(np.int64)
        v = np.rint(fy * pts[:, 1] / pts[:, 2] + cy).astype(np.int64)
        hh, ww = mask_ok.shape
        inside = (u >= 0) & (u < ww) & (v >= 0) & (v < hh)
        keep = np.ones(len(pts), bool)
        keep[inside] = mask_ok[v[inside], u[inside]]
        pts = pts[keep]
    return pts

