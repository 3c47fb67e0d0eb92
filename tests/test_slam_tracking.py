import numpy as np

from endomd_batch.config.models import GateSettings, TrackingSettings
from endomd_batch.geometry.se3 import exp_so3, from_rt, inv
from endomd_batch.matching.base import Matches
from endomd_batch.slam.gate import gate
from endomd_batch.slam.memory import Keyframe, KeyframeBank
from endomd_batch.slam.tracker import DepthView, track, transient_weights

K = np.array([[60.0, 0, 39.5], [0, 60.0, 31.5], [0, 0, 1]])
H, W = 64, 80


def _plane_view(T_c2w: np.ndarray) -> DepthView:
    """z-depth of the world plane Z = 30 seen from camera pose T_c2w (camera looks along +Z)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_w = rays @ T_c2w[:3, :3].T
    t = (30.0 - T_c2w[2, 3]) / d_w[..., 2]
    z = t  # ray z-component is 1 in the camera
    return DepthView(z.astype(np.float32), np.ones((H, W), bool))


def _true_matches(T_cur: np.ndarray, T_ref: np.ndarray, cur: DepthView, step: int = 2) -> Matches:
    v, u = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    u, v = u.ravel().astype(float), v.ravel().astype(float)
    z = cur.depth[v.astype(int), u.astype(int)]
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    T = inv(T_ref) @ T_cur
    q = pc @ T[:3, :3].T + T[:3, 3]
    ur, vr = K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2], K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]
    ok = (ur >= 0) & (vr >= 0) & (ur <= W - 1) & (vr <= H - 1)
    return Matches(np.stack([u, v], 1)[ok].astype(np.float32), np.stack([ur, vr], 1)[ok].astype(np.float32),
                   np.ones(ok.sum(), np.float32), n_attempted=u.size)


def test_tracking_recovers_relative_pose_and_high_rho():
    T_ref = np.eye(4)
    T_cur = from_rt(exp_so3(np.array([0.01, -0.02, 0.005])), np.array([0.3, -0.2, 0.5]))
    cur, ref = _plane_view(T_cur), _plane_view(T_ref)
    m = _true_matches(T_cur, T_ref, cur)
    r = track(m, cur, ref, K, TrackingSettings(), grid_step_px=2)
    # nearest-pixel depth lookup limits precision to ~0.1 mm here
    np.testing.assert_allclose(r.T_cur_to_ref[:3, 3], (inv(T_ref) @ T_cur)[:3, 3], atol=0.1)
    assert r.rho > 0.8 and r.n_valid == len(m)


def test_scrambled_matches_give_low_rho():
    T = from_rt(np.eye(3), np.array([0, 0, 0.4]))
    cur, ref = _plane_view(T), _plane_view(np.eye(4))
    m = _true_matches(T, np.eye(4), cur)
    rng = np.random.default_rng(0)
    scrambled = Matches(m.uv_cur, m.uv_ref[rng.permutation(len(m))], m.conf, m.n_attempted)
    r = track(scrambled, cur, ref, K, TrackingSettings(), grid_step_px=2)
    assert r.rho < 0.15


def test_transient_alpha_downweights_matches():
    uv = np.array([[1.0, 1.0], [5.0, 5.0]])
    alpha = np.zeros((8, 8))
    alpha[5, 5] = 0.5
    np.testing.assert_allclose(transient_weights(uv, alpha, 2.0), [1.0, 0.25])
    np.testing.assert_allclose(transient_weights(uv, None, 2.0), [1.0, 1.0])


def test_gate_thresholds():
    s = GateSettings(min_match_fraction=0.15, min_valid_pairs=500)
    assert gate(0.15, 500, s)
    assert not gate(0.149, 10_000, s)
    assert not gate(0.9, 499, s)


def _kf(pos, desc):
    d = np.asarray(desc, float)
    return Keyframe(pos, np.eye(4), None, None, None, d / np.linalg.norm(d))


def test_bank_is_bounded_and_evicts_the_most_redundant_old_keyframe():
    bank = KeyframeBank(max_size=4, protect_recent=2)
    bank.add(_kf(0, [1, 0, 0]))
    bank.add(_kf(1, [1, 0.01, 0]))  # near-duplicate of 0
    bank.add(_kf(2, [0, 1, 0]))
    bank.add(_kf(3, [0, 0, 1]))
    bank.add(_kf(4, [1, 1, 1]))
    assert len(bank) == 4 and bank.evicted == 1
    kept = [k.position for k in bank]
    assert 2 in kept and 3 in kept and 4 in kept and (0 in kept) != (1 in kept)


def test_retrieval_ranks_by_descriptor_similarity():
    bank = KeyframeBank(max_size=10, protect_recent=2)
    for i, d in enumerate([[1, 0, 0], [0, 1, 0], [0.7, 0.7, 0], [0, 0, 1]]):
        bank.add(_kf(i, d))
    got = [k.position for k in bank.retrieve(np.array([1.0, 0.1, 0]) / np.linalg.norm([1, 0.1, 0]), 2)]
    assert got == [0, 2]
