"""The per-sequence loop on short synthetic sequences (slow: a few SLAM runs on tiny images)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from endomd_batch.config import IngestSettings, load_config
from endomd_batch.data.framestore import Frame, FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.evaluate.trajectory import position_errors_mm
from endomd_batch.export.frames_csv import COLUMNS, MAP_COLUMNS, read_frames_csv
from endomd_batch.export.tum import read_tum
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.matching.dis import DISMatcher
from endomd_batch.slam.gate import gate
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


CUT_GATE = ["gate.min_match_fraction=0.3"]


@pytest.fixture(scope="module")
def cut_run(flush_store, tmp_path_factory):
    """A cut in the video: five frames of one colon, then six of another (nothing in memory or
    in the map matches them), so the loop stays lost until the new frames re-anchor. τ_ρ is
    raised from 0.15: the other colon's texture relocalizes at ρ ≈ 0.19 against this one's."""
    path, _ = flush_store
    root = tmp_path_factory.mktemp("cut")
    generate_sequence(root, SynthSpec(name="t", frames=6, width=337, height=270, seed=23,
                                      flush_count=0, drop_count=0, debris_count=0))
    ingest_sequence(root / "t", root / "frames.h5", IngestSettings(width_px=100, height_px=80))
    with FrameStore(path) as a, FrameStore(root / "frames.h5") as b:
        np.testing.assert_allclose(a.K, b.K)
        frames = [a.frame(p) for p in range(5)] + [b.frame(p) for p in range(6)]
        sysm = _system(a, *CUT_GATE)
    for pos, f in enumerate(frames):
        sysm.process(Frame(pos, pos, f.rgb, f.depth, f.valid))
    return sysm.result().logs


def test_a_gate_closed_frame_logs_the_track_the_gate_rejected(cut_run):
    """ρ and N_valid of a lost frame are those of the track the gate turned down (the reference
    track, or the best relocalization hypothesis), not of the step against the previous frame,
    which passes the gate while the new frames chain up: a row never reads gate 0 with figures
    that pass the gate."""
    paths = [lg.path for lg in cut_run]
    assert paths[:5] == [FramePath.INIT] + [FramePath.TRACKED] * 4
    # lost from the cut until the chain of new frames is long enough to re-anchor on: the
    # frames before the re-anchoring one tracked reliably against their predecessors
    k = paths.index(FramePath.REANCHORED)
    assert k >= 8 and paths[5:k] == [FramePath.LOST] * (k - 5)
    settings = load_config(None, OVERRIDES + CUT_GATE).gate
    for lg in cut_run:
        if not lg.gate:
            assert not gate(lg.rho, lg.n_valid, settings), (lg.frame, lg.rho, lg.n_valid)
        else:
            assert lg.path is FramePath.INIT or gate(lg.rho, lg.n_valid, settings), lg.frame


def test_frames_log_the_mapping_statistics(memory_run):
    res, _, _, (a, b) = memory_run
    n = 0
    for lg in res.logs:
        # every frame fits something (static + transient, or its transient set alone)
        assert None not in (lg.map_added, lg.map_pruned, lg.map_recycled, lg.map_loss)
        assert lg.n_static == n + lg.map_added - lg.map_pruned, lg.frame
        if not lg.mapped:  # the static map is frozen on gated-out frames
            assert lg.map_added == lg.map_pruned == 0
        assert np.isfinite(lg.map_loss) and lg.map_loss > 0
        n = lg.n_static
    assert res.logs[0].map_added == res.logs[0].n_static > 0
    assert sum(lg.map_recycled for lg in res.logs) > 0


def test_nothing_draws_from_torchs_global_generator(flush_store):
    """The run's randomness is its own numpy generator: reseeding torch's global generator
    after the system is built changes nothing."""
    path, _ = flush_store
    runs = []
    with FrameStore(path) as s:
        for seed in (1, 2):
            sysm = _system(s)
            torch.manual_seed(seed)
            for pos in range(8):
                sysm.process(s.frame(pos))
            runs.append((sysm.result().poses, sysm.mapper.field.params))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    for k, v in runs[0][1].items():
        assert torch.equal(v, runs[1][1][k]), k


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
    header = (tmp_path / "out" / "frames.csv").read_text().splitlines()[0]
    assert tuple(header.split(",")) == COLUMNS + MAP_COLUMNS  # no lens column without evidence
    rows = read_frames_csv(tmp_path / "out" / "frames.csv")
    assert len(rows) == len(ts) and all(r.lens_fraction is None for r in rows)
    # the mapping statistics account for the static map's size, row by row
    n = 0
    for r in rows:
        assert r.n_static == n + r.map_added - r.map_pruned
        n = r.n_static
    assert {r.path for r in rows} >= {"init", "tracked", "lost"}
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
