"""The one intrinsics type: image size and pinhole intrinsics of a view (OpenCV convention:
+x right, +y down, +z forward; pixel (u, v) has its centre at image coordinates (u, v), as with
an OpenCV K matrix).

The renderer takes it (`splat.Camera` is this class), and so do the omni → pinhole undistortion
(`data.undistort.fit_pinhole` returns one) and the ground truth's remap. Its rays are
`geometry.pinhole`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.errors import InputError
from endomd_batch.geometry import pinhole


@dataclass(frozen=True)
class Camera:
    """Image size (px) and pinhole intrinsics (px) of one view."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if int(self.width) != self.width or int(self.height) != self.height:
            raise InputError(f"camera size must be integers, got {self.width}x{self.height}")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"camera {name} must be finite, got {getattr(self, name)}")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"camera focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @classmethod
    def from_K(cls, K, width: int, height: int) -> Camera:
        """Build from a 3x3 intrinsic matrix (array or tensor)."""
        k = torch.as_tensor(K, dtype=torch.float64).reshape(3, 3)
        return cls(int(width), int(height), float(k[0, 0]), float(k[1, 1]),
                   float(k[0, 2]), float(k[1, 2]))

    def K(self, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> torch.Tensor:
        """The 3x3 intrinsic matrix (a tensor)."""
        return torch.tensor(self._rows(), dtype=dtype, device=device)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix as a float64 array (what a frame store records as /K)."""
        return np.array(self._rows(), dtype=np.float64)

    def _rows(self) -> list[list[float]]:
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]

    def scaled(self, factor: float) -> Camera:
        """The camera of the image resized by `factor` (pixel centres stay at integers)."""
        w, h = round(self.width * factor), round(self.height * factor)
        sx, sy = w / self.width, h / self.height
        return Camera(w, h, self.fx * sx, self.fy * sy,
                      (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def pixel_rays(self, device: torch.device | str = "cpu",
                   dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(H, W, 3) ray through each pixel centre scaled to z = 1: ((u − cx)/fx, (v − cy)/fy, 1).
        Times a z-depth map (…[..., None]) it gives the camera-frame points."""
        v, u = torch.meshgrid(torch.arange(self.height, device=device, dtype=dtype),
                              torch.arange(self.width, device=device, dtype=dtype), indexing="ij")
        return pinhole.rays(u, v, self.fx, self.fy, self.cx, self.cy)

    @property
    def focal_mean(self) -> float:
        return 0.5 * (self.fx + self.fy)
