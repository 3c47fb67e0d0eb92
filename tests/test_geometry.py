import numpy as np
import pytest

from endomd_batch.geometry.procrustes import robust_procrustes, weighted_procrustes
from endomd_batch.geometry.se3 import (
    exp_so3,
    from_rt,
    inv,
    log_so3,
    matrix_from_quat_wxyz,
    quat_wxyz_from_matrix,
    transform,
)


def _random_pose(rng):
    return from_rt(exp_so3(rng.normal(size=3) * 0.5), rng.normal(size=3) * 5)


def test_procrustes_recovers_a_rigid_motion_exactly_from_noiseless_pairs():
    rng = np.random.default_rng(0)
    T = _random_pose(rng)
    A = rng.uniform(-20, 20, (200, 3))
    B = transform(T, A)
    est, s = weighted_procrustes(A, B, rng.uniform(0.1, 1, 200))
    assert s == 1.0
    np.testing.assert_allclose(est, T, atol=1e-10)


def test_procrustes_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(50, 3))
    B = A * np.array([1, 1, -1])  # a mirror image: best rotation, not the reflection
    T, _ = weighted_procrustes(A, B)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_umeyama_scale():
    rng = np.random.default_rng(2)
    T = _random_pose(rng)
    A = rng.normal(size=(30, 3))
    B = 2.5 * (A @ T[:3, :3].T) + T[:3, 3]
    est, s = weighted_procrustes(A, B, with_scale=True)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(est[:3, :3], T[:3, :3], atol=1e-10)


def test_robust_procrustes_degrades_gracefully_with_outliers():
    rng = np.random.default_rng(3)
    T = _random_pose(rng)
    A = rng.uniform(-20, 20, (400, 3))
    B = transform(T, A) + rng.normal(scale=0.05, size=A.shape)
    out = rng.random(400) < 0.3
    B[out] += rng.uniform(-15, 15, (out.sum(), 3))  # 30 % gross outliers
    plain, _ = weighted_procrustes(A, B)
    fit = robust_procrustes(A, B, np.ones(400), huber_mm=0.5, iterations=8)
    err_plain = np.linalg.norm(plain[:3, 3] - T[:3, 3])
    err_robust = np.linalg.norm(fit.T[:3, 3] - T[:3, 3])
    assert err_robust < 0.05 and err_robust < err_plain / 5
    assert (fit.residual_mm[~out] < 0.3).mean() > 0.95


def test_se3_helpers_round_trip():
    rng = np.random.default_rng(4)
    for _ in range(20):
        T = _random_pose(rng)
        np.testing.assert_allclose(inv(T) @ T, np.eye(4), atol=1e-12)
        R = T[:3, :3]
        np.testing.assert_allclose(exp_so3(log_so3(R)), R, atol=1e-9)
        np.testing.assert_allclose(matrix_from_quat_wxyz(quat_wxyz_from_matrix(R)), R, atol=1e-12)
