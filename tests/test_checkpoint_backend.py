"""A checkpoint is tied to the rasterizer backend that ran, resolved for the device (`auto`:
gsplat on a GPU worker, the fused kernel or torch on a CPU one): they do not round alike, so a
resume on another backend would not give the run's result (issue 13)."""

from pathlib import Path

import pytest
import torch
from slamfactory import interrupted_run, store_fixture

from endomd_batch.config import load_config
from endomd_batch.job.checkpoints import CheckpointStore
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.splat.raster_cpp import kernel_available

BASE = ["device=cpu", "mapping.iterations=2", "densify.pixel_stride_px=2",
        "decomposition.transient_per_frame=30", "checkpoint.every_frames=3"]


def test_a_checkpoint_of_another_backend_is_refused_with_a_note(tmp_path):
    made = CheckpointStore(tmp_path, "store", "config", backend="cpp")
    made.save(3, {"x": torch.arange(3)})
    notes: list[str] = []
    assert CheckpointStore(tmp_path, "store", "config", backend="torch").load_latest(
        notes.append, lambda c: c.state) is None
    assert len(notes) == 1 and "cpp rasterizer" in notes[0] and "torch" in notes[0]
    found = CheckpointStore(tmp_path, "store", "config", backend="cpp").load_latest(
        notes.append, lambda c: c.state)
    assert found is not None and len(notes) == 1
    loaded, state = found
    assert loaded.n_processed == 3 and torch.equal(state["x"], torch.arange(3))


store = store_fixture("backend", seed=3, frames=10, flush_frames=2, debris_count=0,
                      width_px=84, height_px=67)


def _interrupted(store: Path, out: Path, backend: str, stop_after: int) -> None:
    interrupted_run(store, out, [*BASE, f"render.backend={backend}"], stop_after)


@pytest.mark.skipif(not kernel_available(), reason="the fused CPU kernel is not built here")
def test_resume_follows_the_resolved_backend(store, tmp_path, one_torch_thread):
    out = tmp_path / "run"
    _interrupted(store, out, "cpp", stop_after=5)  # checkpoint after 3 frames
    notes: list[str] = []
    res = run_slam_stage(store, out, load_config(None, [*BASE, "render.backend=torch"]),
                         report=notes.append)
    assert res.resumed_from is None  # started over, and said why
    assert any("made with the cpp rasterizer, this run renders with torch" in n for n in notes)
    # `auto` on this CPU is the fused kernel: the checkpoint it made resumes
    _interrupted(store, out, "cpp", stop_after=5)
    res = run_slam_stage(store, out, load_config(None, [*BASE, "render.backend=auto"]))
    assert res.resumed_from == 3 and res.notes == ()
