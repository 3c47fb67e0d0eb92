"""Renders the evaluation compares with the frames: the final static map at the estimated poses,
and the composite Î = Î^t + (1 − α^t)·Î^s (Eq. 6) with the transient field the run exported."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endomd_batch.config import EndoMDConfig
from endomd_batch.device import resolve_device
from endomd_batch.export.exr import mask_name, read_alpha_exr
from endomd_batch.export.transient import MASK_DIR, RENDERS_NAME, TransientRenders
from endomd_batch.splat.render import composite
from endomd_batch.splat.static_map import StaticMapRenderer, StaticRender

__all__ = ["StaticRender", "StaticRenderer", "TransientOutputs"]


class StaticRenderer(StaticMapRenderer):
    """The final static map rendered with the run's render settings on the run's device (the
    CPU where the named GPU is not there: reading outputs back gives the same either way)."""

    def __init__(self, ply_path: Path, K: np.ndarray, width: int, height: int, cfg: EndoMDConfig):
        super().__init__(ply_path, K, width, height, cfg.render,
                         resolve_device(cfg.device, fall_back_to_cpu=True))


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
        return np.clip(composite(static_rgb, r.rgb(index), r.alpha(index)), 0.0, 1.0)

    def close(self) -> None:
        if self._renders is not None:
            self._renders.close()
            self._renders = None
