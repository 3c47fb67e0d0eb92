"""The transient field's per-frame outputs: `transient/NNNN.exr` and `transient_renders.h5`.

The EXR masks are what a reviewer opens (α^t per processed frame, float32), each written
atomically as its frame is processed. The HDF5 file keeps, per processed frame in order, α^t and
the premultiplied transient colour Î^t as uint8, so that the evaluation can recompose
Î = Î^t + (1 − α^t)·Î^s with its own static render. While the SLAM runs, those rows are
buffered and committed at each checkpoint as an atomically written part file
(`transient_parts/NNNNNN.h5`, NNNNNN = frames processed when it was committed); the run's end
merges the parts into `transient_renders.h5`. An HDF5 file being appended to when a worker is
killed can be left unreadable; a part is either complete or absent, so a resumed run keeps the
parts up to its checkpoint and drops the rest.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np

from endomd_batch.atomic import atomic_path
from endomd_batch.errors import InputError
from endomd_batch.export.exr import mask_name, write_alpha_exr
from endomd_batch.outputs_contract import MASK_DIR, PARTS_DIR, RENDERS_NAME

__all__ = ["MASK_DIR", "PARTS_DIR", "RENDERS_NAME", "TransientRenders", "TransientWriter",
           "remove_transient_outputs"]


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(x, np.float32) * 255.0), 0, 255).astype(np.uint8)


def _part_end(path: Path) -> int | None:
    try:
        return int(path.stem)
    except ValueError:
        return None


def _create(f: h5py.File, n: int, height: int, width: int) -> None:
    f.create_dataset("frame_index", (n,), dtype=np.int64)
    for name, shape in (("alpha", (n, height, width)), ("rgb", (n, height, width, 3))):
        f.create_dataset(name, shape, dtype=np.uint8, chunks=(1, *shape[1:]),
                         compression="gzip", compression_opts=1, shuffle=True)
    f.attrs["alpha_scale"] = 255.0
    f.attrs["rgb"] = "premultiplied transient colour, linear 0..255"


class TransientWriter:
    """Receives TransientFrame objects from the SLAM (its on_transient callback)."""

    def __init__(self, out_dir: Path, width: int, height: int, resume_at: int = 0):
        """`resume_at`: frames processed at the checkpoint a run resumes from (0: a fresh run,
        which removes every earlier output of this writer)."""
        self.out_dir = Path(out_dir)
        self.parts = self.out_dir / PARTS_DIR
        self.h, self.w = height, width
        self.buffer: list[tuple[int, np.ndarray, np.ndarray]] = []
        if resume_at == 0:
            shutil.rmtree(self.out_dir / MASK_DIR, ignore_errors=True)
            shutil.rmtree(self.parts, ignore_errors=True)
        (self.out_dir / RENDERS_NAME).unlink(missing_ok=True)
        self.parts.mkdir(parents=True, exist_ok=True)
        (self.out_dir / MASK_DIR).mkdir(exist_ok=True)
        for part in self.parts.iterdir():
            end = _part_end(part)
            if end is None or end > resume_at:  # beyond the checkpoint (or a stray temp file)
                part.unlink()

    def __call__(self, tf) -> None:
        write_alpha_exr(self.out_dir / MASK_DIR / mask_name(tf.frame), tf.mask, tf.lens)
        self.buffer.append((int(tf.frame), _u8(tf.alpha), _u8(tf.rgb)))

    def commit(self, n_processed: int) -> None:
        """Write the buffered rows as the part ending at `n_processed` (before a checkpoint)."""
        if not self.buffer:
            return
        with atomic_path(self.parts / f"{n_processed:06d}.h5") as tmp, h5py.File(tmp, "w") as f:
            _create(f, len(self.buffer), self.h, self.w)
            f["frame_index"][:] = [b[0] for b in self.buffer]
            for i, (_, a, c) in enumerate(self.buffer):
                f["alpha"][i] = a
                f["rgb"][i] = c
        self.buffer = []

    def finish(self, n_processed: int) -> None:
        """Commit what is left and merge every part, in order, into transient_renders.h5."""
        self.commit(n_processed)
        parts = sorted((p for p in self.parts.iterdir() if _part_end(p) is not None),
                       key=_part_end)
        sources = [h5py.File(p, "r") for p in parts]
        try:
            n = sum(len(s["frame_index"]) for s in sources)
            with atomic_path(self.out_dir / RENDERS_NAME) as tmp, h5py.File(tmp, "w") as f:
                _create(f, n, self.h, self.w)
                i = 0
                for src in sources:
                    k = len(src["frame_index"])
                    for name in ("frame_index", "alpha", "rgb"):
                        f[name][i:i + k] = src[name][()]
                    i += k
        finally:
            for src in sources:
                src.close()
        shutil.rmtree(self.parts, ignore_errors=True)


def remove_transient_outputs(out_dir: Path) -> None:
    """A run without the transient field must not leave an earlier run's masks beside its map."""
    out_dir = Path(out_dir)
    shutil.rmtree(out_dir / MASK_DIR, ignore_errors=True)
    shutil.rmtree(out_dir / PARTS_DIR, ignore_errors=True)
    (out_dir / RENDERS_NAME).unlink(missing_ok=True)


class TransientRenders:
    """Reads `transient_renders.h5` row by row (the layout `_create` writes): frame i's α^t and
    premultiplied colour as float32 in [0, 1]. Raises InputError on a file that is not one."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "r")
        except OSError:
            raise InputError("not a readable HDF5 file", self.path) from None
        missing = [k for k in ("frame_index", "alpha", "rgb") if k not in self._f]
        if missing:
            self._f.close()
            raise InputError(f"missing dataset {missing[0]!r}", self.path)
        self.frame_index = self._f["frame_index"][()]
        self._row = {int(i): r for r, i in enumerate(self.frame_index)}
        self._scale = float(self._f.attrs.get("alpha_scale", 255.0))

    def __contains__(self, index: int) -> bool:
        return index in self._row

    def _read(self, name: str, index: int | slice) -> np.ndarray:
        row = index if isinstance(index, slice) else self._row[index]
        return self._f[name][row].astype(np.float32) / self._scale

    def alpha(self, index: int | slice) -> np.ndarray:
        """α^t of frame `index` (original frame index), or of the rows in a slice."""
        return self._read("alpha", index)

    def rgb(self, index: int | slice) -> np.ndarray:
        """Premultiplied transient colour of frame `index`, or of the rows in a slice."""
        return self._read("rgb", index)

    def close(self) -> None:
        self._f.close()
