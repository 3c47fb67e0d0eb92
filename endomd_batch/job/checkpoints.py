"""SLAM checkpoints on disk: `<out_dir>/checkpoints/NNNNNN.pt`, NNNNNN = frames processed.

Each file is a torch.save of tensors and plain values only (the SLAM's state_dict plus a header),
written atomically and read back with `torch.load(weights_only=True)`, so a checkpoint cannot run
code. The header ties a checkpoint to its inputs: the frame store's content hash, the hash of
the configuration that decides the result (`stage_config.STAGE_CONFIG_SECTIONS["slam
checkpoint"]`: not `device`, `export`, `evaluation` or `checkpoint` — a run may resume on another
GPU of the cohort's pool)
and the rasterizer backend that ran (resolved for the device: `auto` is gsplat on a GPU worker,
the fused kernel or torch on a CPU one, and they do not round alike, so a resume on another
backend would not give the run's result). A checkpoint that does not load — truncated, another
schema, other inputs, another backend — is reported and the next older one is tried.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import torch

from endomd_batch.atomic import write_bytes_atomic
from endomd_batch.config import EndoMDConfig
from endomd_batch.faults import fault_point
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.stage_config import stage_config_hash

# 2: the SLAM loop state as slam/loop_state.py encodes it; 3: every component in the codecs of
# checkpoint_codec.py (the Gaussian fields with their optimiser's own state_dict and their
# per-Gaussian buffers: the static map's provenance)
SCHEMA = 3


def result_config_hash(cfg: EndoMDConfig) -> str:
    return stage_config_hash("slam checkpoint", cfg.model_dump(mode="json"))


T = TypeVar("T")  # what a checkpoint is restored into (never a str: that is the reason it is not)


@dataclass(frozen=True)
class Loaded:
    n_processed: int
    state: dict
    path: Path


class CheckpointStore:
    def __init__(self, out_dir: Path, store_hash: str, config_hash: str, backend: str,
                 keep: int = 2):
        """`backend`: the rasterizer this run renders with (`splat.render.resolve_backend`)."""
        self.dir = SequenceOutputs(out_dir).checkpoints
        self.header = {"schema": SCHEMA, "store_hash": store_hash, "config_hash": config_hash,
                       "backend": backend}
        self.keep = keep

    def paths(self) -> list[Path]:
        """Checkpoint files, newest (most frames processed) first."""
        if not self.dir.is_dir():
            return []
        out = []
        for p in self.dir.glob("*.pt"):
            try:
                out.append((int(p.stem), p))
            except ValueError:
                continue
        return [p for _, p in sorted(out, reverse=True)]

    def save(self, n_processed: int, state: dict) -> Path:
        buf = io.BytesIO()
        torch.save({"header": {**self.header, "n_processed": n_processed}, "state": state}, buf)
        path = self.dir / f"{n_processed:06d}.pt"
        fault_point("checkpoint.save", path.name)  # fault-injection tests (disk filled here)
        write_bytes_atomic(path, buf.getvalue())
        for old in self.paths()[self.keep:]:
            old.unlink(missing_ok=True)
        return path

    def load_latest(self, report: Callable[[str], None],
                    try_restore: Callable[[Loaded], T | str]) -> tuple[Loaded, T] | None:
        """The newest checkpoint that loads, matches these inputs and restores, with what
        `try_restore(loaded)` made of it; reports each one skipped. `try_restore` returns the
        restored value, or a string saying why this state cannot be restored (e.g. it was
        written by a version of the loop with other state fields) — such a checkpoint is skipped
        like the others."""
        for path in self.paths():
            try:
                blob = torch.load(path, map_location="cpu", weights_only=True)
                header = blob["header"]
                state = blob["state"]
            except Exception as exc:  # truncated or not a checkpoint at all
                report(f"{path}: checkpoint does not load ({type(exc).__name__}: "
                       f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}); trying an older one")
                continue
            if header.get("schema") != SCHEMA:
                report(f"{path}: checkpoint schema {header.get('schema')} is not {SCHEMA}; "
                       "trying an older one")
                continue
            if header.get("store_hash") != self.header["store_hash"]:
                report(f"{path}: checkpoint is of another frame store; not resuming from it")
                continue
            if header.get("config_hash") != self.header["config_hash"]:
                report(f"{path}: checkpoint was made with another configuration; not resuming "
                       "from it")
                continue
            if header.get("backend") != self.header["backend"]:
                made = header.get("backend") or "an unrecorded"
                report(f"{path}: checkpoint was made with the {made} rasterizer, this run renders "
                       f"with {self.header['backend']} (the result would differ); not resuming "
                       "from it")
                continue
            loaded = Loaded(int(header["n_processed"]), state, path)
            restored = try_restore(loaded)
            if isinstance(restored, str):
                report(f"{path}: checkpoint state does not fit this run ({restored}); trying an "
                       "older one")
                continue
            return loaded, restored
        return None

    def clear(self) -> None:
        for p in self.paths():
            p.unlink(missing_ok=True)
