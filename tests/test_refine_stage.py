"""The refine stage end to end on a tiny synthetic sequence (slow: SLAM and refine runs)."""

from __future__ import annotations

import contextlib
import filecmp
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from slamfactory import store_fixture

from endomd_batch.config import load_config
from endomd_batch.evaluate.sequence import evaluate_sequence
from endomd_batch.job.refine_stage import run_refine_stage
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.refine.refit import Refit
from endomd_batch.splat.ply import read_ply

pytestmark = pytest.mark.slow
OVERRIDES = ["device=cpu", "mapping.iterations=3", "densify.pixel_stride_px=2",
             "decomposition.transient_per_frame=60", "decomposition.lens_evidence.enabled=true",
             "render.light_falloff_exponent=0.9", "render.light_cosine_exponent=0.45",
             "refine.enabled=true", "refine.checkpoint_every_frames=5"]

store = store_fixture("refine", seed=7, frames=22, flush_frames=4, debris_count=1, width_px=84,
                      height_px=67)


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def online(store, tmp_path_factory) -> Path:
    """A sequence folder holding only the online SLAM's outputs (in online/)."""
    out = tmp_path_factory.mktemp("seq")
    _online_slam(store, out)
    return out


def _copy_online(online: Path, dst: Path) -> Path:
    shutil.copytree(online / "online", dst / "online")
    return dst


@contextlib.contextmanager
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _online_slam(store: Path, out: Path) -> None:
    with _one_thread():
        run_slam_stage(store, out / "online", load_config(None, OVERRIDES))


def _refine(store: Path, out: Path, progress=None, overrides: list[str] = ()):
    with _one_thread():
        return run_refine_stage(store, out, load_config(None, OVERRIDES + list(overrides)),
                                progress=progress)


@pytest.fixture(scope="module")
def refined(store, online, tmp_path_factory) -> Path:
    out = _copy_online(online, tmp_path_factory.mktemp("ref"))
    _refine(store, out)
    return out


def test_refine_writes_the_refined_outputs_and_keeps_the_online_ones(refined, online):
    outs = SequenceOutputs(refined)
    run = json.loads(outs.refine_run.read_text())
    assert run["status"] == "ok" and run["frames"] == 22
    assert not outs.refine_work.exists()  # its scratch and checkpoints are gone
    # the online outputs are untouched beside the refined ones
    for name in ("trajectory.txt", "static_gaussians.ply"):
        assert filecmp.cmp(online / "online" / name, refined / "online" / name, shallow=False)
    # refine.trajectory is off by default: the poses are the online ones
    assert filecmp.cmp(outs.online.trajectory, outs.trajectory, shallow=False)
    assert not filecmp.cmp(outs.online.static_ply, outs.static_ply, shallow=False)
    # every frame has a mask; the gate-closed ones keep the online mask
    assert len(list(outs.masks.glob("*.exr"))) == 22
    assert filecmp.cmp(outs.online.frames_csv, outs.frames_csv, shallow=False)
    g = read_ply(outs.static_ply)
    assert len(g.means) == run["n_static"] and torch.isfinite(g.means).all()


def test_refine_does_not_leave_the_map_worse(refined, store):
    """On this sequence (two drops, one debris blob) the re-fitted map renders the clean frames
    no worse than the online one."""
    cfg = load_config(None, OVERRIDES)
    gt = Path(store).parent / "groundtruth" / "s"
    m_ref = evaluate_sequence(refined, cfg, gt, store_path=store)
    m_on = evaluate_sequence(refined / "online", cfg, gt, store_path=store)
    ref = m_ref["images"]["static_vs_clean"]["psnr_db"]
    on = m_on["images"]["static_vs_clean"]["psnr_db"]
    assert ref >= on - 0.3, (ref, on)
    assert m_on["sequence"] == m_ref["sequence"] == refined.name


def test_a_killed_refine_resumes_to_identical_outputs(store, online, refined, tmp_path):
    out = _copy_online(online, tmp_path / "seq")

    def stop(phase, done, total):
        if phase == "refit" and done == 12:  # after the checkpoint at step 10
            raise Interrupt

    with pytest.raises(Interrupt):
        _refine(store, out, stop)
    ckpts = list((SequenceOutputs(out).refine_work / "checkpoints").glob("*.pt"))
    assert len(ckpts) == 1
    res = _refine(store, out)
    assert res.resumed_from == 10
    for name in ("trajectory.txt", "static_gaussians.ply"):
        assert filecmp.cmp(refined / name, out / name, shallow=False), name
    for p in sorted((refined / "transient").glob("*.exr")):
        assert filecmp.cmp(p, out / "transient" / p.name, shallow=False), p.name


def test_switches_each_work_alone(store, online, tmp_path):
    outs = {}
    for name, over in (("masks", ["refine.trajectory=false", "refine.map=false"]),
                       ("trajectory", ["refine.masks=false", "refine.map=false",
                                       "refine.trajectory=true"])):
        out = _copy_online(online, tmp_path / name)
        _refine(store, out, overrides=over)
        outs[name] = SequenceOutputs(out)
    # masks alone: trajectory and map are the online ones (the PLY rewritten value for value)
    m = outs["masks"]
    assert filecmp.cmp(m.online.trajectory, m.trajectory, shallow=False)
    a, b = read_ply(m.online.static_ply), read_ply(m.static_ply)
    assert torch.equal(a.means, b.means) and torch.equal(a.colors, b.colors)
    # trajectory alone: the poses move, the map and the masks do not
    t = outs["trajectory"]
    assert not filecmp.cmp(t.online.trajectory, t.trajectory, shallow=False)
    for p in sorted(t.online.masks.glob("*.exr")):
        assert filecmp.cmp(p, t.masks / p.name, shallow=False)


def test_a_checkpoint_of_other_inputs_is_not_resumed(store, online, tmp_path):
    out = _copy_online(online, tmp_path / "seq")

    def stop(phase, done, total):
        if phase == "refit" and done == 6:
            raise Interrupt

    with pytest.raises(Interrupt):
        _refine(store, out, stop)
    res = _refine(store, out, overrides=["refine.pose_iterations=2"])  # another configuration
    assert res.resumed_from is None


def test_refit_state_round_trips(store, online, refined):
    """The checkpoint holds everything the pass carries (Adam moments, poses, generator)."""
    from endomd_batch.data.framestore import FrameStore
    from endomd_batch.export.tum import read_tum
    from endomd_batch.job.refine_stage import _load_field
    from endomd_batch.splat import Camera

    cfg = load_config(None, OVERRIDES)
    _, poses = read_tum(online / "online" / "trajectory.txt")
    with FrameStore(store) as s:
        cam = Camera.from_K(s.K, s.width, s.height)
    field = _load_field(SequenceOutputs(online).online, cfg, torch.device("cpu"))
    a = Refit(cfg, cam, torch.device("cpu"), field, poses, [True] * len(poses))
    a.next = 7
    a.rng.random()
    b = Refit(cfg, cam, torch.device("cpu"), _load_field(SequenceOutputs(online).online, cfg,
                                                          torch.device("cpu")),
              np.zeros_like(poses), [True] * len(poses))
    b.load_state_dict(a.state_dict())
    assert b.next == 7 and np.array_equal(b.poses, a.poses)
    assert b.rng.random() == a.rng.random()
    assert torch.equal(b.field.means, a.field.means)


def test_the_refit_leaves_out_only_what_both_passes_call(refined):
    """refine.fit_exclusion: `agreed` = final ∩ online; `final` = the final mask."""
    from endomd_batch.export.exr import mask_name, read_exr_channels
    from endomd_batch.job.refine_stage import fit_mask_reader

    outs = SequenceOutputs(refined)
    idx = np.array(sorted(int(p.stem) for p in outs.masks.glob("*.exr")))
    shape = read_exr_channels(outs.masks / mask_name(int(idx[0])))["Y"].shape
    agreed = fit_mask_reader(outs, idx, shape, "agreed")
    final = fit_mask_reader(outs, idx, shape, "final")
    n_final = n_agreed = 0
    for pos, i in enumerate(idx):
        f, a = final(pos), agreed(pos)
        on = read_exr_channels(outs.online.masks / mask_name(int(i)))["Y"] >= 0.5
        assert np.array_equal(a, f & on)
        n_final, n_agreed = n_final + int(f.sum()), n_agreed + int(a.sum())
    assert n_final > n_agreed > 0


def test_on_a_clean_lens_the_pass_calls_nothing_and_keeps_the_map(tmp_path):
    """The clean-lens control of the store above (no drops, no debris; the flush kept): the
    masks call (almost) nothing and the re-fitted map renders the clean frames no worse than
    the online one."""
    from endomd_batch.config import IngestSettings
    from endomd_batch.data.ingest import ingest_sequence
    from endomd_batch.data.synth import SynthSpec, generate_sequence
    from endomd_batch.export.exr import read_exr_channels

    spec = SynthSpec(name="s", frames=22, width=337, height=270, seed=7, flush_count=1,
                     flush_frames=4, drop_count=2, debris_count=1).clean_lens()
    generate_sequence(tmp_path, spec)
    store = tmp_path / "frames.h5"
    ingest_sequence(tmp_path / "s", store, IngestSettings(width_px=84, height_px=67))
    out = tmp_path / "seq"
    _online_slam(store, out)
    _refine(store, out)
    called = [float((read_exr_channels(p)["Y"] >= 0.5).mean())
              for p in sorted((out / "transient").glob("*.exr"))]
    assert np.mean(called) < 0.01
    cfg = load_config(None, OVERRIDES)
    gt = tmp_path / "groundtruth" / "s"
    ref = evaluate_sequence(out, cfg, gt, store_path=store)["images"]["static_vs_clean"]
    on = evaluate_sequence(out / "online", cfg, gt, store_path=store)["images"]["static_vs_clean"]
    assert ref["psnr_db"] >= on["psnr_db"] - 0.3, (ref["psnr_db"], on["psnr_db"])
