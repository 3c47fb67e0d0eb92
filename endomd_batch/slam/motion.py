"""Constant-velocity motion prior and SE(3) interpolation for frames without a reliable pose."""

from __future__ import annotations

import numpy as np

from endomd_batch.geometry.se3 import exp_so3, from_rt, inv, log_so3
from endomd_batch.slam.settings import MemorySettings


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


# Below this travel per frame (mm) the mean motion has no usable direction; the map search then
# steps along the viewing axis (the scope advances along it in a lumen) at this speed.
STILL_SPEED_MM = 1e-3


def prior_step(velocity: np.ndarray, k: int, settings: MemorySettings) -> np.ndarray:
    """The prior's motion for the k-th frame after the last reliable one (k ≥ 1): the mean
    velocity, decayed per frame, and no motion after `motion_prior_max_frames`."""
    if k > settings.motion_prior_max_frames:
        return np.eye(4)
    return scale_motion(velocity, settings.motion_prior_decay ** (k - 1))


def map_search_path(base: np.ndarray, n_frames: int, velocity: np.ndarray,
                    settings: MemorySettings) -> list[np.ndarray]:
    """Map-search hypotheses for a frame `n_frames` after the last reliable pose `base`: poses
    along the prior's direction of motion, out to max(overshoot × the prior's travel, search
    speed × frames), `map_search_spacing_mm` apart (rotation scaled in proportion)."""
    mem = settings
    v = velocity
    speed = float(np.linalg.norm(v[:3, 3]))
    if speed < STILL_SPEED_MM:  # no usable direction: move along the viewing axis
        v, speed = from_rt(np.eye(3), np.array([0.0, 0.0, STILL_SPEED_MM])), STILL_SPEED_MM
    prior_travel = speed * sum(mem.motion_prior_decay ** k for k in range(n_frames))
    reach = max(mem.map_search_overshoot * prior_travel, mem.map_search_speed_mm * n_frames)
    n = int(min(mem.map_search_max_hypotheses, np.ceil(reach / mem.map_search_spacing_mm) + 1))
    return [base @ scale_motion(v, d / speed) for d in np.linspace(0.0, reach, max(n, 2))]
