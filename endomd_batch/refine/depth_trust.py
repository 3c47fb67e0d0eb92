"""Per frame, the depth readings the hindsight pass does not trust, kept on disk while it runs.

A frame whose depth reads nearer than the online map by more than `refine.depth_disagree_rel`
sees something between the scope and the wall the map holds: an artefact on the lens (a drop's
dome, debris, an estimator locked onto either) or noise. The masks phase finds these pixels (it
renders the map at every gate-open frame anyway, refine/evidence.py `scene_depth`); the pose
refinement and the re-fit leave them out, so an artefact the masks missed does not pull a pose
or a Gaussian towards the lens. Stored as packed bits in the pass's scratch folder: 1/8 byte
per pixel and frame, read back one frame at a time.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


class DepthUntrusted:
    """Packed (H, W) bool masks by store position; positions never written read as all False."""

    NAME = "depth_untrusted.h5"

    def __init__(self, f: h5py.File, shape: tuple[int, int]):
        self.f = f
        self.shape = shape

    @classmethod
    def create(cls, path: Path, n_frames: int, shape: tuple[int, int]) -> DepthUntrusted:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = h5py.File(path, "w")
        width = (shape[0] * shape[1] + 7) // 8
        f.create_dataset("bits", (n_frames, width), np.uint8, chunks=(1, width), fillvalue=0)
        f.attrs["height"], f.attrs["width"] = shape
        return cls(f, shape)

    @classmethod
    def open(cls, path: Path) -> DepthUntrusted | None:
        """The file the masks phase wrote, or None (masks off: every reading trusted)."""
        if not path.is_file():
            return None
        f = h5py.File(path, "r")
        return cls(f, (int(f.attrs["height"]), int(f.attrs["width"])))

    def put(self, position: int, mask: np.ndarray) -> None:
        self.f["bits"][position] = np.packbits(np.asarray(mask, bool).ravel())

    def get(self, position: int) -> np.ndarray:
        bits = self.f["bits"][position]
        n = self.shape[0] * self.shape[1]
        return np.unpackbits(bits, count=n).astype(bool).reshape(self.shape)

    def close(self) -> None:
        self.f.close()

    def __enter__(self) -> DepthUntrusted:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
