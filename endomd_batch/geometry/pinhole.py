"""The pinhole camera model, once: back-projection of pixels to camera-frame points and
projection of camera-frame points to pixels (OpenCV convention: +x right, +y down, +z forward;
pixel (u, v) has its centre at image coordinates (u, v), as with an OpenCV K matrix).

The functions take and return numpy arrays or torch tensors alike (they use only arithmetic and
`stack`), so every caller — the tracker and ICP in float64 numpy, densification and the renderer
in torch, the lens evidence in float32 — evaluates the same expressions in the same order.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

# A camera-frame point is in front of the camera when its z exceeds this (mm): far below any
# depth an endoscope measures (≥ 1 mm), so it only keeps a division by z finite.
MIN_Z_MM = 1e-6


def _stack(parts: list[Any]) -> Any:
    if isinstance(parts[0], torch.Tensor):
        return torch.stack(parts, -1)
    return np.stack(parts, -1)


def ray_xy(u: Any, v: Any, fx: float, fy: float, cx: float, cy: float) -> tuple[Any, Any]:
    """(x/z, y/z) of the ray through pixel (u, v): ((u − cx)/fx, (v − cy)/fy), unstacked, so u
    and v may broadcast (a (1, W) row against an (H, 1) column, as the lens evidence's flow)."""
    return (u - cx) / fx, (v - cy) / fy


def rays(u: Any, v: Any, fx: float, fy: float, cx: float, cy: float) -> Any:
    """(..., 3) ray through pixel (u, v) scaled to z = 1: ((u − cx)/fx, (v − cy)/fy, 1)."""
    x, y = ray_xy(u, v, fx, fy, cx, cy)
    one = torch.ones_like(x) if isinstance(x, torch.Tensor) else np.ones_like(x)
    return _stack([x, y, one])


def backproject(u: Any, v: Any, z: Any, fx: float, fy: float, cx: float, cy: float) -> Any:
    """(..., 3) camera-frame points of pixels (u, v) at z-depth z: ((u − cx)/fx·z, (v − cy)/fy·z, z).
    Bit-identical to `rays(...) * z[..., None]` (the same operations in the same order)."""
    return _stack([(u - cx) / fx * z, (v - cy) / fy * z, z])


def project(x: Any, y: Any, z: Any, fx: float, fy: float, cx: float, cy: float) -> tuple[Any, Any]:
    """Pixel coordinates (u, v) of camera-frame points (x, y, z): (fx·x/z + cx, fy·y/z + cy).
    The caller guards z (points behind the camera project to meaningless pixels)."""
    return fx * x / z + cx, fy * y / z + cy


def project_inverse_depth(x: Any, y: Any, inv_z: Any, fx: float, fy: float, cx: float, cy: float
                          ) -> tuple[Any, Any]:
    """Pixel coordinates (fx·x·(1/z) + cx, fy·y·(1/z) + cy) for a caller that has already formed
    and guarded 1/z once (the lens evidence: NaN behind the camera). Not bit-identical to
    `project` (a product by 1/z rounds differently from a quotient by z), hence its own name."""
    return fx * x * inv_z + cx, fy * y * inv_z + cy


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(v, u) integer pixel coordinates of an image, each (H, W) (np.mgrid order)."""
    v, u = np.mgrid[0:height, 0:width]
    return v, u


def intrinsics_entries(K: np.ndarray) -> tuple[Any, Any, Any, Any]:
    """(fx, fy, cx, cy) of a numpy 3×3 K as K's own scalars (np.float64 for a float64 K).

    Not Python floats: numpy lets a Python float adapt to a float32 operand (the result stays
    float32) while an np.float64 scalar promotes it to float64, so callers that mix float32
    pixel coordinates (the matcher's) with a float64 K keep computing in float64 this way."""
    return K[0, 0], K[1, 1], K[0, 2], K[1, 2]
