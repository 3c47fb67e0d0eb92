"""Constant-velocity motion prior and SE(3) interpolation for frames without a reliable pose."""

from __future__ import annotations

import numpy as np

from endomd_batch.geometry.se3 import exp_so3, from_rt, inv, log_so3


def mean_velocity(poses: list[np.ndarray]) -> np.ndarray:
    """Mean per-frame relative motion T_{i−1}⁻¹·T_i of a run of camera-to-world poses."""
    if len(poses) < 2:
        return np.eye(4)
    rels = [inv(a) @ b for a, b in zip(poses[:-1], poses[1:])]
    w = np.mean([log_so3(r[:3, :3]) for r in rels], axis=0)
    t = np.mean([r[:3, 3] for r in rels], axis=0)
    return from_rt(exp_so3(w), t)


def interpolate(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction s ∈ [0, 1] of the way from a to b (geodesic on rotation, linear on t)."""
    rel = inv(a) @ b
    step = from_rt(exp_so3(s * log_so3(rel[:3, :3])), np.zeros(3))
    out = a @ step
    out[:3, 3] = (1 - s) * a[:3, 3] + s * b[:3, 3]
    return out


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """The fraction s of a relative motion (rotation angle and translation both scaled)."""
    return from_rt(exp_so3(s * log_so3(T[:3, :3])), s * T[:3, 3])
