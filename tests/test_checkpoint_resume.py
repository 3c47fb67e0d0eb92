"""Checkpoints and exact resume of the SLAM stage (slow: a few SLAM runs on tiny images)."""

from __future__ import annotations

import filecmp
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from slamfactory import interrupted_run, reference_fixture, store_fixture

from endomd_batch.config import load_config
from endomd_batch.export.exr import read_alpha_exr
from endomd_batch.export.transient import RENDERS_NAME, TransientRenders
from endomd_batch.export.tum import read_tum
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.outputs_contract import CHECKPOINT_DIR
from endomd_batch.splat.ply import read_ply

pytestmark = pytest.mark.slow
OVERRIDES = ["device=cpu", "mapping.iterations=3", "render.backend=auto",  # the default: cpp on CPU
             "densify.pixel_stride_px=2", "decomposition.transient_per_frame=60",
             "checkpoint.every_frames=4",
             # the camera's light: per-Gaussian normals travel through the checkpoints too
             "render.light_falloff_exponent=0.9", "render.light_cosine_exponent=0.45"]


store = store_fixture("ckpt", seed=5, frames=22, flush_frames=5, debris_count=1, width_px=84,
                      height_px=67)
reference = reference_fixture(OVERRIDES)


def _interrupted_run(store: Path, out: Path, stop_after: int):
    interrupted_run(store, out, OVERRIDES, stop_after)


def _assert_same_outputs(a: Path, b: Path) -> None:
    _, pa = read_tum(a / "trajectory.txt")
    _, pb = read_tum(b / "trajectory.txt")
    assert pa.shape == pb.shape
    assert np.abs(pa[:, :3, 3] - pb[:, :3, 3]).max() <= 1e-6  # mm
    ga, gb = read_ply(a / "static_gaussians.ply"), read_ply(b / "static_gaussians.ply")
    assert torch.equal(ga.means, gb.means) and torch.equal(ga.colors, gb.colors)
    assert ga.normals is not None and torch.equal(ga.normals, gb.normals)  # the light is on
    ra, rb = TransientRenders(a / RENDERS_NAME), TransientRenders(b / RENDERS_NAME)
    try:
        assert np.array_equal(ra.frame_index, rb.frame_index)
        assert np.array_equal(ra.alpha(slice(None)), rb.alpha(slice(None)))
        assert np.array_equal(ra.rgb(slice(None)), rb.rgb(slice(None)))
        ia = ra.frame_index
    finally:
        ra.close()
        rb.close()
    exrs = sorted(p.name for p in (a / "transient").iterdir())
    assert exrs == sorted(p.name for p in (b / "transient").iterdir()) and len(exrs) == len(ia)
    for name in exrs:
        assert np.array_equal(read_alpha_exr(a / "transient" / name),
                              read_alpha_exr(b / "transient" / name))
    assert filecmp.cmp(a / "trajectory.txt", b / "trajectory.txt", shallow=False)


def test_resume_after_an_interruption_equals_the_uninterrupted_run(store, reference, tmp_path,
                                                                   one_torch_thread):
    out = tmp_path / "out"
    _interrupted_run(store, out, stop_after=10)  # checkpoints at 4 and 8
    kept = sorted(p.name for p in (out / CHECKPOINT_DIR).iterdir())
    assert kept == ["000004.pt", "000008.pt"]
    assert not (out / RENDERS_NAME).exists() and not (out / "trajectory.txt").exists()
    res = run_slam_stage(store, out, load_config(None, OVERRIDES))
    assert res.resumed_from == 8 and res.notes == ()
    _assert_same_outputs(reference, out)
    info = json.loads((out / "slam_run.json").read_text())
    assert info["resumed_from"] == 8 and info["frames"] == 22 and info["peak_rss_mb"] > 50


def test_a_corrupt_checkpoint_is_reported_and_the_previous_one_used(store, reference, tmp_path,
                                                                    one_torch_thread):
    out = tmp_path / "out"
    _interrupted_run(store, out, stop_after=14)  # checkpoints at 8 and 12 kept
    newest = out / CHECKPOINT_DIR / "000012.pt"
    newest.write_bytes(newest.read_bytes()[:1000])  # truncated, as by a full disk
    seen: list[str] = []
    res = run_slam_stage(store, out, load_config(None, OVERRIDES), report=seen.append)
    assert res.resumed_from == 8
    assert len(seen) == 1 and "000012.pt" in seen[0] and "does not load" in seen[0]
    _assert_same_outputs(reference, out)


def _add_loop_field(path: Path) -> None:
    """Rewrite a checkpoint as a version of the loop with one more state field would have."""
    blob = torch.load(path, weights_only=True)
    blob["state"]["loop"]["field_of_another_version"] = 1
    torch.save(blob, path)


def test_a_checkpoint_whose_state_does_not_fit_is_skipped_not_fatal(store, reference, tmp_path,
                                                                    one_torch_thread):
    out = tmp_path / "out"
    _interrupted_run(store, out, stop_after=14)  # checkpoints at 8 and 12 kept
    _add_loop_field(out / CHECKPOINT_DIR / "000012.pt")
    seen: list[str] = []
    res = run_slam_stage(store, out, load_config(None, OVERRIDES), report=seen.append)
    assert res.resumed_from == 8
    assert len(seen) == 1 and "000012.pt" in seen[0] and "does not fit" in seen[0]
    _assert_same_outputs(reference, out)


def test_a_finished_run_with_unfitting_checkpoints_starts_over_and_keeps_its_masks(
        store, reference, tmp_path, one_torch_thread):
    """The state is tried before any file is touched: a finished run whose checkpoints no
    longer fit (all of them) reruns from the start instead of failing with its transient rows
    moved aside."""
    out = tmp_path / "out"
    run_slam_stage(store, out, load_config(None, OVERRIDES))
    for p in (out / CHECKPOINT_DIR).glob("*.pt"):
        _add_loop_field(p)
    (out / "static_gaussians.ply").unlink()
    seen: list[str] = []
    res = run_slam_stage(store, out, load_config(None, OVERRIDES), report=seen.append)
    assert res.resumed_from is None
    assert len(seen) == 2 and all("does not fit" in s for s in seen)
    _assert_same_outputs(reference, out)


def test_a_checkpoint_of_another_configuration_is_not_resumed(store, tmp_path, one_torch_thread):
    out = tmp_path / "out"
    _interrupted_run(store, out, stop_after=6)
    other = load_config(None, OVERRIDES + ["mapping.iterations=2"])
    seen: list[str] = []
    res = run_slam_stage(store, out, other, report=seen.append)
    assert res.resumed_from is None
    assert seen and all("another configuration" in s for s in seen)


def test_no_pickle_in_checkpoints(store, tmp_path, one_torch_thread):
    """Checkpoints load with weights_only=True: tensors and plain values only."""
    out = tmp_path / "out"
    _interrupted_run(store, out, stop_after=5)
    blob = torch.load(out / CHECKPOINT_DIR / "000004.pt", weights_only=True)
    assert blob["header"]["n_processed"] == 4
    assert len(blob["state"]["loop"]["poses"]) == 4


def test_a_sigkilled_slam_command_resumes_to_the_same_result(store, reference, tmp_path):
    """The real thing: `endomd-batch slam` killed with SIGKILL once a checkpoint exists, then run
    again, ends where an uninterrupted run ends."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "endomd_batch", "slam", str(store), str(out)]
    for o in OVERRIDES:
        cmd += ["--set", o]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the reference ran on one thread
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while not list((out / CHECKPOINT_DIR).glob("000008.pt")) and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "trajectory.txt").exists()
    # a kill inside an atomic write (an EXR mask, here) leaves its temporary: the resumed command
    # sweeps it, as `process` does at the start of every job (else it stays among the outputs)
    (out / "transient").mkdir(exist_ok=True)
    (out / "transient" / ".0003.exr.k1ll3d.part.exr").write_bytes(b"half an EXR")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "resumed after frame" in done.stderr
    _assert_same_outputs(reference, out)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cpu_loaded_field_state_continues_on_cuda():
    """Checkpoints load on the CPU (map_location); the field goes to the run's device while
    Adam's step counters stay on the CPU, and optimisation continues there."""
    from endomd_batch.splat import GaussianField

    f = GaussianField.from_tensors(means=torch.rand(5, 3), log_scales=torch.zeros(5, 1),
                                   logit_opacities=torch.zeros(5), colors=torch.rand(5, 3))
    f.zero_grad()
    (f.means.sum() + f.colors.sum()).backward()
    f.step()
    g = GaussianField.from_state_dict(f.state_dict(), f.settings, torch.device("cuda"))
    assert g.means.is_cuda and g.optimizer.state[g.means]["exp_avg"].is_cuda
    g.zero_grad()
    (g.means.sum() + g.colors.sum()).backward()
    g.step()
