"""Metric definitions checked against constructions with known answers and against references
(evo for ATE/RPE — GPL, imported here only; pytorch-msssim for SSIM)."""

import csv
import json

import numpy as np
import pytest
import torch

from endomd_batch.evaluate.image import mask_scores, psnr, ssim
from endomd_batch.evaluate.lpips import LPIPS
from endomd_batch.evaluate.summary import (
    format_summary_csv,
    is_ablation,
    summary_rows,
    table2,
    write_summary,
)
from endomd_batch.evaluate.trajectory import associate, ate, rpe
from endomd_batch.export.tum import read_tum, write_tum
from endomd_batch.geometry.se3 import from_rt


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _trajectory(n=40, seed=0):
    """A wandering camera path (c2w, mm) with turning orientations."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    pos = np.cumsum(rng.normal(0, 1.0, (n, 3)) + [0, 0, 0.8], axis=0)
    for i in range(n):
        poses[i, :3, :3] = _rot([0.3, 1, 0.2], 3.0 * i) @ _rot([1, 0, 0], 20 * np.sin(i / 5))
        poses[i, :3, 3] = pos[i]
    return poses


def test_umeyama_recovers_a_known_rigid_transform():
    gt = _trajectory()
    T = from_rt(_rot([1, -2, 0.5], 73.0), np.array([10.0, -4.0, 25.0]))
    est = np.linalg.inv(T) @ gt  # est = T⁻¹·gt, so gt = T·est
    res = ate(est, gt)
    np.testing.assert_allclose(res.alignment, T, atol=1e-9)
    assert res.rmse_mm < 1e-9


def test_umeyama_with_scale_recovers_a_similarity():
    gt = _trajectory()
    R, t, s = _rot([0, 1, 1], 40.0), np.array([1.0, 2.0, 3.0]), 2.5
    est = gt.copy()
    est[:, :3, 3] = (gt[:, :3, 3] - t) @ R / s  # gt = s·R·est + t
    res = ate(est, gt, with_scale=True)
    assert res.scale == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(res.alignment[:3, :3], R, atol=1e-9)
    assert res.rmse_mm < 1e-9


def test_ate_of_gt_plus_known_noise_is_the_noise_rmse():
    """Noise orthogonal to what the alignment can absorb (zero mean, uncorrelated with the path):
    the best alignment is then exactly the applied rigid motion, and ATE = RMSE of the noise."""
    gt = _trajectory(60, seed=3)
    c = gt[:, :3, 3]
    A = np.column_stack([np.ones(len(c)), c])
    noise = np.random.default_rng(7).normal(0, 0.4, c.shape)
    noise -= A @ np.linalg.lstsq(A, noise, rcond=None)[0]
    est = gt.copy()
    est[:, :3, 3] += noise
    T = from_rt(_rot([0.2, 0.1, 1], -35.0), np.array([-7.0, 3.0, 1.0]))
    res = ate(np.linalg.inv(T) @ est, gt)
    expected = float(np.sqrt(np.mean(np.sum(noise**2, axis=1))))
    assert expected > 0.3
    assert res.rmse_mm == pytest.approx(expected, rel=1e-9)
    np.testing.assert_allclose(res.errors_mm, np.linalg.norm(noise, axis=1), atol=1e-9)


def _evo_pair(tmp_path):
    gt = _trajectory(50, seed=1)
    rng = np.random.default_rng(2)
    est = gt.copy()
    est[:, :3, 3] += np.cumsum(rng.normal(0, 0.05, (50, 3)), axis=0)  # drift
    for i in range(50):
        est[i, :3, :3] = est[i, :3, :3] @ _rot(rng.normal(size=3), rng.normal(0, 1.0))
    est = from_rt(_rot([1, 1, 0], 25.0), np.array([3.0, 0.0, -2.0])) @ est
    ts = np.arange(50, dtype=float)
    write_tum(tmp_path / "gt.txt", ts, gt)
    write_tum(tmp_path / "est.txt", ts[2:], est[2:])  # the estimate misses two frames
    return tmp_path / "gt.txt", tmp_path / "est.txt"


def _ours(gt_path, est_path):
    ts_e, P = read_tum(est_path)
    ts_g, Q = read_tum(gt_path)
    i_e, i_g = associate(ts_e, ts_g)
    assert len(i_e) == 48
    return P[i_e], Q[i_g]


def test_ate_agrees_with_evo_ape(tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt_path, est_path = _evo_pair(tmp_path)
    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_rmse = ape.get_statistic(metrics.StatisticsType.rmse)

    P, Q = _ours(gt_path, est_path)
    ours = ate(P, Q)
    assert evo_rmse > 0.1
    assert abs(ours.rmse_mm - evo_rmse) < 1e-6
    np.testing.assert_allclose(ours.errors_mm, ape.error, atol=1e-6)


def test_rpe_agrees_with_evo_rpe(tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt_path, est_path = _evo_pair(tmp_path)
    P, Q = _ours(gt_path, est_path)
    r_t, r_r = rpe(P, Q)
    for relation, ours in ((metrics.PoseRelation.translation_part, r_t),
                           (metrics.PoseRelation.rotation_angle_deg, r_r)):
        ref = file_interface.read_tum_trajectory_file(str(gt_path))
        est = file_interface.read_tum_trajectory_file(str(est_path))
        ref, est = sync.associate_trajectories(ref, est)
        m = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, est))
        np.testing.assert_allclose(ours, m.error, atol=1e-6)


def test_psnr_of_known_images():
    a = np.zeros((20, 30, 3))
    assert psnr(a, a + 0.1) == pytest.approx(20.0, abs=1e-9)  # MSE 0.01
    b = a.copy()
    b[:10] = 0.5  # half the pixels off by 0.5: MSE 0.125
    assert psnr(a, b) == pytest.approx(10 * np.log10(8.0), abs=1e-9)
    assert psnr(a, a) == pytest.approx(100.0)  # identical: capped, not infinite


def test_ssim_of_constant_images_is_the_luminance_term():
    a, b = np.full((16, 16, 3), 0.2), np.full((16, 16, 3), 0.4)
    c1 = 0.01**2
    expected = (2 * 0.2 * 0.4 + c1) / (0.2**2 + 0.4**2 + c1)
    assert ssim(a, b) == pytest.approx(expected, abs=1e-12)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)


def test_ssim_matches_pytorch_msssim_with_the_same_window():
    from pytorch_msssim import ssim as ref_ssim

    rng = np.random.default_rng(0)
    a = rng.random((48, 60, 3))
    b = np.clip(a + rng.normal(0, 0.15, a.shape), 0, 1)

    def t(x):
        return torch.tensor(x).permute(2, 0, 1)[None]

    ref = ref_ssim(t(a), t(b), data_range=1.0, win_size=11, win_sigma=1.5).item()
    ours = ssim(a, b, 1.0, 11, 1.5)
    assert 0.3 < ours < 0.95
    assert ours == pytest.approx(ref, abs=1e-6)


def test_mask_scores_count_pixels():
    pred = np.zeros((4, 4), bool)
    truth = np.zeros((4, 4), bool)
    pred[:2] = True  # 8 px
    truth[1:3] = True  # 8 px, 4 shared
    s = mask_scores(pred, truth)
    assert s["iou"] == pytest.approx(4 / 12)
    assert s["f1"] == pytest.approx(8 / 16)
    assert mask_scores(np.zeros(3, bool), np.zeros(3, bool))["iou"] is None


def _random_lpips_state(seed=0):
    g = torch.Generator().manual_seed(seed)
    shapes = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3),
              10: (256, 256, 3)}
    state = {}
    for i, (o, c, k) in shapes.items():
        state[f"features.{i}.weight"] = torch.randn(o, c, k, k, generator=g) * 0.05
        state[f"features.{i}.bias"] = torch.zeros(o)
    for k, o in enumerate((64, 192, 384, 256, 256)):
        state[f"lin{k}.model.1.weight"] = torch.rand(1, o, 1, 1, generator=g)
    return state


def test_lpips_net_is_a_distance_and_loads_weights_only(tmp_path):
    path = tmp_path / "lpips_alex.pth"
    torch.save(_random_lpips_state(), path)
    from endomd_batch.evaluate.lpips import lpips_metric

    lp = lpips_metric(path, torch.device("cpu"))
    rng = np.random.default_rng(1)
    a = rng.random((64, 64, 3))
    b = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1)
    assert lp(a, a) == pytest.approx(0.0, abs=1e-9)
    d_ab = lp(a, b)
    assert d_ab > 0 and d_ab == pytest.approx(lp(b, a), rel=1e-5)
    assert lp(a, np.clip(a + rng.normal(0, 0.4, a.shape), 0, 1)) > d_ab  # more noise, farther


def test_lpips_weights_missing_a_layer_is_a_config_error(tmp_path):
    from endomd_batch.errors import ConfigError

    state = _random_lpips_state()
    del state["lin2.model.1.weight"]
    with pytest.raises(ConfigError, match="lin2"):
        LPIPS(state, torch.device("cpu"), tmp_path / "w.pth")


def _write_metrics(root, name, ate_mm, psnr_db, memory=True):
    d = root / name
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps({
        "ablation": {"memory": memory, "decomposition": True},
        "trajectory": {"available": True, "ate_rmse_mm": ate_mm},
        "images": {"available": True, "composite_vs_observed": {"psnr_db": psnr_db, "lpips": None}},
        "gate": {"available": False, "reason": "no labels"},
    }))


def test_summary_csv_has_a_row_per_sequence_and_mean_and_std(tmp_path):
    _write_metrics(tmp_path, "a", 1.0, 20.0)
    _write_metrics(tmp_path, "b", 2.0, 22.0)
    _write_metrics(tmp_path, "c", 4.0, 27.0, memory=False)
    write_summary(tmp_path)
    with open(tmp_path / "summary.csv", newline="") as fh:
        rows = {r["sequence"]: r for r in csv.DictReader(fh)}
    assert list(rows) == ["a", "b", "c", "mean", "std"]
    assert float(rows["mean"]["ate_rmse_mm"]) == pytest.approx(7 / 3, rel=1e-8)
    assert float(rows["std"]["ate_rmse_mm"]) == pytest.approx(np.sqrt(42 / 18), rel=1e-8)
    assert float(rows["mean"]["psnr_db"]) == pytest.approx(23.0)
    assert float(rows["std"]["psnr_db"]) == pytest.approx(np.std([20, 22, 27], ddof=1), rel=1e-8)
    assert rows["a"]["lpips"] == "" and rows["mean"]["lpips"] == ""  # unavailable, not zero
    assert rows["c"]["memory"] == "0"
    assert format_summary_csv(summary_rows(tmp_path)) == (tmp_path / "summary.csv").read_text()
    rows = summary_rows(tmp_path)
    assert is_ablation(rows) and table2(rows).row_count == 2  # memory off / on
    assert not is_ablation(rows[:2])


def test_summary_of_a_root_without_metrics_is_an_input_error(tmp_path):
    from endomd_batch.errors import InputError

    with pytest.raises(InputError, match="run evaluate first"):
        write_summary(tmp_path)


def test_a_killed_summary_write_leaves_no_temporary_behind_the_next(tmp_path):
    """A kill between the temporary and the rename leaves `.summary.csv.*.part.csv`; the next
    summary write removes it once it is stale, and a fresh one (another command writing at the
    same moment) stays."""
    import os
    import signal
    import subprocess
    import sys
    import time

    _write_metrics(tmp_path, "a", 1.0, 20.0)
    env = dict(os.environ, ENDOMD_FAULTS="atomic:summary.csv=kill")
    code = ("import sys; from endomd_batch.evaluate.summary import write_summary; "
            "write_summary(sys.argv[1])")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, timeout=120)
    assert res.returncode == -signal.SIGKILL
    (left,) = tmp_path.glob(".summary.csv.*.part*")
    fresh = tmp_path / ".summary.csv.other.part.csv"
    fresh.write_text("in progress")
    old = time.time() - 3600
    os.utime(left, (old, old))
    write_summary(tmp_path)
    assert not left.exists() and fresh.exists()
    assert (tmp_path / "summary.csv").is_file()
