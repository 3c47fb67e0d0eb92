"""Synthetic flush sequences for SLAM-stage tests, and interrupted runs of the stage on them."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from endomd_batch.config import IngestSettings, load_config
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.job.slam_stage import SlamStageResult, run_slam_stage


class Interrupt(Exception):
    """Raised from a progress callback to stop a run midway (as a crash would)."""


def flush_store(root: Path, *, seed: int, frames: int, flush_frames: int, debris_count: int,
                width_px: int, height_px: int) -> Path:
    """A synthetic colon sequence with one flush and two lens drops, ingested at width_px ×
    height_px; returns the frame store's path."""
    generate_sequence(root, SynthSpec(name="s", frames=frames, width=337, height=270, seed=seed,
                                      flush_count=1, flush_frames=flush_frames, drop_count=2,
                                      debris_count=debris_count))
    ingest_sequence(root / "s", root / "frames.h5",
                    IngestSettings(width_px=width_px, height_px=height_px))
    return root / "frames.h5"


def reference_run(store: Path, out: Path, overrides: list[str]) -> SlamStageResult:
    """An uninterrupted run on one torch thread (what resumed runs are compared with)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = run_slam_stage(store, out, load_config(None, overrides))
    finally:
        torch.set_num_threads(threads)
    assert res.resumed_from is None
    return res


def store_fixture(name: str, **spec):
    """A module-scoped fixture: the frame store of `flush_store(**spec)`."""
    @pytest.fixture(scope="module")
    def store(tmp_path_factory) -> Path:
        return flush_store(tmp_path_factory.mktemp(name), **spec)
    return store


def reference_fixture(overrides: list[str]):
    """A module-scoped fixture: the output folder of a reference run on the `store` fixture."""
    @pytest.fixture(scope="module")
    def reference(store, tmp_path_factory) -> Path:
        out = tmp_path_factory.mktemp("ref")
        reference_run(store, out, overrides)
        return out
    return reference


def interrupted_run(store: Path, out: Path, overrides: list[str], stop_after: int) -> None:
    """A run stopped once `stop_after` frames are done (its checkpoints stay behind)."""
    def progress(done, total, log):
        if done == stop_after:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_slam_stage(store, out, load_config(None, overrides), progress=progress)
