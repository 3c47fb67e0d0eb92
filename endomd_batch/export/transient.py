"""The transient field's per-frame outputs: `transient/NNNN.exr` and `transient_renders.h5`.

The EXR masks are what a reviewer opens (α^t per processed frame, float32). The HDF5 file keeps,
per processed frame in order, α^t and the premultiplied transient colour Î^t as uint8, so that
the evaluation can recompose Î = Î^t + (1 − α^t)·Î^s with its own static render. It grows while
the SLAM runs under a temporary name and is renamed when the run completes; a resumed run cuts
it back to the frames its checkpoint has processed.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import h5py
import numpy as np

from endomd_batch.export.exr import mask_name, write_alpha_exr

MASK_DIR = "transient"
RENDERS_NAME = "transient_renders.h5"
PARTIAL_SUFFIX = ".partial"


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(x, np.float32) * 255.0), 0, 255).astype(np.uint8)


class TransientWriter:
    """Receives TransientFrame objects from the SLAM (its on_transient callback)."""

    def __init__(self, out_dir: Path, width: int, height: int, keep_frames: int = 0):
        """`keep_frames`: rows of an existing partial file to keep (resume); 0 starts afresh."""
        self.out_dir = Path(out_dir)
        self.final = self.out_dir / RENDERS_NAME
        self.partial = self.out_dir / (RENDERS_NAME + PARTIAL_SUFFIX)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / MASK_DIR).mkdir(exist_ok=True)
        self.h, self.w = height, width
        resumed = False
        if keep_frames > 0 and self.partial.exists():
            try:
                self.f = h5py.File(self.partial, "r+")
                if len(self.f["frame_index"]) >= keep_frames:
                    for name in ("frame_index", "alpha", "rgb"):
                        self.f[name].resize(keep_frames, axis=0)
                    resumed = True
                else:
                    self.f.close()
            except (OSError, KeyError):
                resumed = False
        if not resumed:
            if keep_frames > 0:
                raise RuntimeError(f"{self.partial}: has fewer than {keep_frames} frames")
            with contextlib.suppress(FileNotFoundError):
                self.partial.unlink()
            self.f = h5py.File(self.partial, "w")
            self.f.create_dataset("frame_index", (0,), maxshape=(None,), dtype=np.int64,
                                  chunks=(1024,))
            self.f.create_dataset("alpha", (0, height, width), maxshape=(None, height, width),
                                  dtype=np.uint8, chunks=(1, height, width), compression="gzip",
                                  compression_opts=1, shuffle=True)
            self.f.create_dataset("rgb", (0, height, width, 3), maxshape=(None, height, width, 3),
                                  dtype=np.uint8, chunks=(1, height, width, 3), compression="gzip",
                                  compression_opts=1, shuffle=True)
            self.f.attrs["alpha_scale"] = 255.0
            self.f.attrs["rgb"] = "premultiplied transient colour, linear 0..255"

    @property
    def n_frames(self) -> int:
        return len(self.f["frame_index"])

    def __call__(self, tf) -> None:
        write_alpha_exr(self.out_dir / MASK_DIR / mask_name(tf.frame), tf.alpha)
        n = self.n_frames
        for name in ("frame_index", "alpha", "rgb"):
            self.f[name].resize(n + 1, axis=0)
        self.f["frame_index"][n] = tf.frame
        self.f["alpha"][n] = _u8(tf.alpha)
        self.f["rgb"][n] = _u8(tf.rgb)

    def flush(self) -> None:
        """Make what has been written durable (before a checkpoint refers to it)."""
        self.f.flush()

    def finish(self) -> None:
        self.f.flush()
        self.f.close()
        with open(self.partial, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(self.partial, self.final)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.f.close()


def read_transient_renders(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame_index (N,), alpha (N, H, W) float32 in [0, 1], rgb (N, H, W, 3) float32)."""
    with h5py.File(path, "r") as f:
        return (f["frame_index"][:], f["alpha"][:].astype(np.float32) / 255.0,
                f["rgb"][:].astype(np.float32) / 255.0)
