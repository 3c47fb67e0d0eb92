"""Renders the evaluation compares with the frames: the final static map at the estimated poses,
and the composite Î = Î^t + (1 − α^t)·Î^s (Eq. 6) with the transient field the run exported."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from endomd_batch.config import EndoMDConfig
from endomd_batch.export.exr import mask_name, read_alpha_exr
from endomd_batch.export.transient import MASK_DIR, RENDERS_NAME, TransientRenders
from endomd_batch.splat.camera import Camera
from endomd_batch.splat.ply import read_ply
from endomd_batch.splat.render import render


def eval_device(cfg: EndoMDConfig) -> torch.device:
    d = cfg.device
    if d == "auto":
        d = "cuda" if torch.cuda.is_available() else "cpu"
    if d.startswith("cuda") and not torch.cuda.is_available():
        d = "cpu"
    return torch.device(d)


@dataclass
class StaticRender:
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1], over the config's background
    depth: np.ndarray  # (H, W) float32 mm, 0 where the map is empty
    alpha: np.ndarray  # (H, W) float32 static silhouette


class StaticRenderer:
    """The final static map (static_gaussians.ply) rendered with the run's render settings."""

    def __init__(self, ply_path: Path, K: np.ndarray, width: int, height: int, cfg: EndoMDConfig):
        self.device = eval_device(cfg)
        # three scale columns whatever the field was: an isotropic map renders the same
        self.gaussians = read_ply(ply_path, isotropic=False, device=self.device)
        self.camera = Camera.from_K(K, width, height)
        self.settings = cfg.render

    @torch.no_grad()
    def __call__(self, c2w: np.ndarray) -> StaticRender:
        w2c = torch.as_tensor(np.linalg.inv(c2w), dtype=torch.float32, device=self.device)
        r = render(self.gaussians, self.camera, w2c, self.settings)
        return StaticRender(r.static_rgb.clamp(0, 1).float().cpu().numpy(),
                            r.depth.float().cpu().numpy(), r.alpha.float().cpu().numpy())


class TransientOutputs:
    """The transient field a run exported: per-frame alpha (EXR) and the HDF5 renders
    (export.transient.TransientRenders) that the composite is rebuilt from."""

    def __init__(self, out_dir: Path):
        self.exr_dir = out_dir / MASK_DIR
        self.h5_path = out_dir / RENDERS_NAME
        self._renders = TransientRenders(self.h5_path) if self.h5_path.is_file() else None

    @property
    def has_alpha(self) -> bool:
        return self._renders is not None or self.exr_dir.is_dir()

    def alpha(self, index: int) -> np.ndarray | None:
        """The exported transient alpha of a frame: the EXR mask (what a reviewer opens and
        what is scored), else the HDF5 copy; None without either."""
        p = self.exr_dir / mask_name(index)
        if p.is_file():
            return read_alpha_exr(p)
        if self._renders is not None and index in self._renders:
            return self._renders.alpha(index)
        return None

    def composite(self, index: int, static_rgb: np.ndarray) -> np.ndarray | None:
        """Î = Î^t + (1 − α^t)·Î^s (Eq. 6) from the HDF5 row (alpha and colour quantised alike),
        or None without this frame's transient render."""
        r = self._renders
        if r is None or index not in r:
            return None
        return np.clip(r.rgb(index) + (1.0 - r.alpha(index))[..., None] * static_rgb, 0.0, 1.0)

    def close(self) -> None:
        if self._renders is not None:
            self._renders.close()
            self._renders = None
