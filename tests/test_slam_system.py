"""The per-sequence loop on short synthetic sequences (slow: a few SLAM runs on tiny images)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from endomd_batch.config import IngestSettings, load_config
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.evaluate.trajectory import position_errors_mm
from endomd_batch.export.frames_csv import COLUMNS, read_frames_csv
from endomd_batch.export.tum import read_tum
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.matching.dis import DISMatcher
from endomd_batch.slam.system import FramePath, SlamSystem
from endomd_batch.splat.ply import read_ply

pytestmark = pytest.mark.slow
OVERRIDES = ["device=cpu", "mapping.iterations=2", "render.backend=torch", "densify.pixel_stride_px=2"]


@pytest.fixture(scope="module")
def flush_store(tmp_path_factory) -> tuple[Path, list[tuple[int, int]]]:
    root = tmp_path_factory.mktemp("slam")
    res = generate_sequence(root, SynthSpec(name="s", frames=26, width=337, height=270, seed=11,
                                            flush_count=1, flush_frames=6, drop_count=2,
                                            debris_count=1))
    ingest_sequence(root / "s", root / "frames.h5", IngestSettings(width_px=100, height_px=80))
    return root / "frames.h5", res.flush_intervals


def _system(store: FrameStore, *extra: str) -> SlamSystem:
    cfg = load_config(None, OVERRIDES + list(extra))
    return SlamSystem(cfg, store.K, store.width, store.height, DISMatcher(), torch.device("cpu"))


@pytest.fixture(scope="module")
def memory_run(flush_store):
    """One run with memory on; the static parameters are snapshotted around the flush."""
    path, flushes = flush_store
    (a, b), = flushes
    snaps = {}
    with FrameStore(path) as s:
        sysm = _system(s)
        for f in s:
            if f.position in (a, b):
                snaps[f.position] = {k: v.detach().clone() for k, v in sysm.mapper.field.params.items()}
            sysm.process(f)
        return sysm.result(), position_errors_mm(sysm.result().poses, s.poses_gt), snaps, (a, b)


def test_gate_closes_on_the_flush_and_relocalization_recovers(memory_run):
    res, err, _, (a, b) = memory_run
    gates = np.array([lg.gate for lg in res.logs])
    assert not gates[a:b].any()  # every flushed frame is gated out
    assert gates[:a].all()
    recovered = next(i for i in range(b, len(gates)) if gates[i])
    assert recovered - b <= 2
    assert res.logs[recovered].path in (FramePath.RELOCALIZED, FramePath.REANCHORED)
    assert err[recovered] < 1.0 and err.max() < 1.5


def test_static_map_is_bit_identical_across_gated_out_frames(memory_run):
    res, _, snaps, (a, b) = memory_run
    assert not any(lg.mapped for lg in res.logs[a:b])
    for k, v in snaps[a].items():
        assert torch.equal(v, snaps[b][k]), k


def test_without_memory_every_frame_is_tracked_and_mapped(flush_store):
    path, _ = flush_store
    with FrameStore(path) as s:
        sysm = _system(s, "memory.enabled=false")
        for f in s:
            sysm.process(f)
    logs = sysm.result().logs
    assert all(lg.mapped for lg in logs)
    assert not any(lg.relocalized for lg in logs)


def test_stage_writes_the_contract_and_reruns_from_the_cache_identically(flush_store, tmp_path):
    path, _ = flush_store
    store = tmp_path / "frames.h5"
    store.write_bytes(path.read_bytes())
    cfg = load_config(None, OVERRIDES)
    first = run_slam_stage(store, tmp_path / "out", cfg)
    ts, poses = read_tum(tmp_path / "out" / "trajectory.txt")
    with FrameStore(store) as s:
        assert ts.tolist() == s.frame_index.tolist()
    rows = read_frames_csv(tmp_path / "out" / "frames.csv")
    assert tuple(rows[0].keys()) == COLUMNS and len(rows) == len(ts)
    assert {r["path"] for r in rows} >= {"init", "tracked", "lost"}
    g = read_ply(tmp_path / "out" / "static_gaussians.ply")
    assert len(g.means) == first.n_static > 300
    assert np.isfinite(g.means.numpy()).all()
    assert (tmp_path / "out" / "trajectory_gt.txt").is_file()
    assert load_config(tmp_path / "out" / "config.yaml") == cfg
    assert first.matcher_pairs_computed > 0
    second = run_slam_stage(store, tmp_path / "out2", cfg)
    assert second.matcher_pairs_computed == 0  # every pair came from the cache
    ts2, poses2 = read_tum(tmp_path / "out2" / "trajectory.txt")
    np.testing.assert_array_equal(poses, poses2)  # same seed → same trajectory, bit for bit
    assert (tmp_path / "out" / "trajectory.txt").read_bytes() == (tmp_path / "out2" / "trajectory.txt").read_bytes()
