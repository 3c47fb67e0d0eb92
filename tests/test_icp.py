import numpy as np

from endomd_batch.geometry.icp import icp_point_to_plane
from endomd_batch.geometry.se3 import exp_so3, from_rt, inv

K = np.array([[50.0, 0, 39.5], [0, 50.0, 31.5], [0, 0, 1]])


def _bumpy_depth(T_c2w: np.ndarray, h=64, w=80) -> np.ndarray:
    """z-depth of the surface Z = 30 + 2 sin(X/3) cos(Y/4) seen from T (ray marching)."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    dw = d @ T_c2w[:3, :3].T
    o = T_c2w[:3, 3]
    t = np.full((h, w), 25.0)
    for _ in range(60):  # fixed-point on f(t) = Z(t) - surface(X(t), Y(t))
        p = o + dw * t[..., None]
        f = p[..., 2] - (30 + 2 * np.sin(p[..., 0] / 3) * np.cos(p[..., 1] / 4))
        t = t - f / dw[..., 2]
    return t.astype(np.float32)  # ray z-component is 1 in the camera: t is z-depth


def test_icp_recovers_a_small_offset_on_curved_geometry():
    T_true = from_rt(exp_so3(np.array([0.01, -0.015, 0.02])), np.array([0.8, -0.5, 0.6]))
    ref = _bumpy_depth(np.eye(4))
    src = _bumpy_depth(T_true)
    ok = np.ones_like(ref, bool)
    r = icp_point_to_plane(src, ok, ref, ok, K, np.eye(4), iterations=20, max_dist_mm=3.0)
    np.testing.assert_allclose(r.T[:3, 3], T_true[:3, 3], atol=0.05)
    assert r.n_inliers > 0.8 * r.n_overlap


def test_icp_reports_low_agreement_far_from_the_truth():
    ref = _bumpy_depth(np.eye(4))
    src = _bumpy_depth(from_rt(np.eye(3), np.array([6.0, 0, 0])))
    ok = np.ones_like(ref, bool)
    r = icp_point_to_plane(src, ok, ref, ok, K, np.eye(4), iterations=10, max_dist_mm=1.0)
    good = icp_point_to_plane(ref, ok, ref, ok, K, inv(np.eye(4)), iterations=2)
    assert r.n_inliers / max(r.n_overlap, 1) < good.n_inliers / max(good.n_overlap, 1)
