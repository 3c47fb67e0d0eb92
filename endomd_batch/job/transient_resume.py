"""Resuming the transient outputs with the SLAM: the rows (α^t, Î^t per processed frame) a run
resuming after a checkpoint must find before it, in the committed parts of an interrupted run
or, for a finished run, split back out of its merged `transient_renders.h5`."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import h5py

from endomd_batch.data.framestore import FrameStore
from endomd_batch.export.transient import TransientWriter
from endomd_batch.outputs_contract import SequenceOutputs

SEED_CHUNK_ROWS = 16  # rows copied at a time when a finished run's transient rows are re-split


def _part_rows(out_dir: Path, upto: int) -> int:
    """Transient rows the committed parts hold for frames before `upto` (-1: a part unreadable)."""
    rows = 0
    for p in SequenceOutputs(out_dir).transient_parts.glob("*.h5"):
        if p.stem.isdigit() and int(p.stem) <= upto:
            try:
                with h5py.File(p, "r") as f:
                    rows += len(f["frame_index"])
            except Exception:  # noqa: BLE001 — h5py raises OSError, KeyError… on damage
                return -1
    return rows


def open_transient(out_dir: Path, store: FrameStore, start: int,
                   intact: bool) -> TransientWriter | None:
    """The transient writer of a run resuming after `start` frames, or None when the rows
    before `start` are gone (the caller then starts over).

    An interrupted run has them in its parts. A finished run merged its parts into
    `transient_renders.h5` and removed them; when that file is intact (`intact`: its ledger
    record matched) its first `start` rows are split back into parts, so a finished run whose
    other outputs were damaged still resumes from its checkpoint."""
    if _part_rows(out_dir, start) == start:
        return TransientWriter(out_dir, store.width, store.height, resume_at=start)
    renders = SequenceOutputs(out_dir).transient_renders
    if not intact or not renders.is_file():
        return None
    seed = out_dir / f".{renders.name}.seed.part.h5"  # swept by the next job if we are killed
    os.replace(renders, seed)
    try:
        with h5py.File(seed, "r") as src:
            index = src["frame_index"][:start]
            if len(index) != start or not (index == store.frame_index[:start]).all():
                return None
            for part in SequenceOutputs(out_dir).transient_parts.glob("*"):
                part.unlink()
            writer = TransientWriter(out_dir, store.width, store.height, resume_at=start)
            for i in range(0, start, SEED_CHUNK_ROWS):
                j = min(start, i + SEED_CHUNK_ROWS)
                writer.buffer = list(zip(index[i:j].tolist(), src["alpha"][i:j],
                                         src["rgb"][i:j], strict=True))
                writer.commit(j)
            return writer
    except Exception:  # noqa: BLE001 — an unreadable file: start over
        return None
    finally:
        with contextlib.suppress(FileNotFoundError):
            seed.unlink()
