"""Renders the evaluation compares with the frames: the final static map at the estimated poses,
and the composite Î = Î^t + (1 − α^t)·Î^s (Eq. 6) with the transient field the run exported."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from endomd_batch.config import EndoMDConfig
from endomd_batch.errors import InputError
from endomd_batch.export.exr import mask_name, read_alpha_exr
from endomd_batch.export.transient import MASK_DIR, RENDERS_NAME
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
        try:
            g = read_ply(ply_path, isotropic=cfg.field.isotropic, device=self.device)
        except InputError:
            if not Path(ply_path).is_file():
                raise
            g = read_ply(ply_path, isotropic=False, device=self.device)
        self.gaussians = g
        self.camera = Camera.from_K(K, width, height)
        self.settings = cfg.render

    @torch.no_grad()
    def __call__(self, c2w: np.ndarray) -> StaticRender:
        w2c = torch.as_tensor(np.linalg.inv(c2w), dtype=torch.float32, device=self.device)
        r = render(self.gaussians, self.camera, w2c, self.settings)
        return StaticRender(r.static_rgb.clamp(0, 1).float().cpu().numpy(),
                            r.depth.float().cpu().numpy(), r.alpha.float().cpu().numpy())


class TransientOutputs:
    """The transient field a run exported: per-frame alpha (EXR) and/or colour (HDF5)."""

    def __init__(self, out_dir: Path):
        self.exr_dir = out_dir / MASK_DIR
        self.h5_path = out_dir / RENDERS_NAME
        self._h5 = None
        self._row: dict[int, int] = {}
        if self.h5_path.is_file():
            import h5py
            import hdf5plugin  # noqa: F401  (in case the writer compressed with LZ4)

            try:
                self._h5 = h5py.File(self.h5_path, "r")
                for k in ("frame_index", "alpha", "rgb"):
                    if k not in self._h5:
                        raise InputError(f"missing dataset {k!r}", self.h5_path)
                idx = self._h5["frame_index"][()]
            except OSError:
                raise InputError("not a readable HDF5 file", self.h5_path) from None
            self._row = {int(i): r for r, i in enumerate(idx)}

    @property
    def has_colour(self) -> bool:
        return self._h5 is not None

    @property
    def has_alpha(self) -> bool:
        return self._h5 is not None or self.exr_dir.is_dir()

    def alpha(self, index: int) -> np.ndarray | None:
        """The exported transient alpha of a frame (EXR first, else the HDF5 copy) or None."""
        p = self.exr_dir / mask_name(index)
        if p.is_file():
            return read_alpha_exr(p)
        if index in self._row:
            return self._h5["alpha"][self._row[index]].astype(np.float32) / 255.0
        return None

    def colour(self, index: int) -> np.ndarray | None:
        """Premultiplied transient colour Î^t (H, W, 3) float32, or None."""
        if index not in self._row:
            return None
        return self._h5["rgb"][self._row[index]].astype(np.float32) / 255.0

    def composite(self, index: int, static_rgb: np.ndarray) -> np.ndarray | None:
        """Î = Î^t + (1 − α^t)·Î^s (Eq. 6), or None without this frame's transient render."""
        if index not in self._row:
            return None
        a = self._h5["alpha"][self._row[index]].astype(np.float32) / 255.0
        return np.clip(self.colour(index) + (1.0 - a)[..., None] * static_rgb, 0.0, 1.0)

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None
