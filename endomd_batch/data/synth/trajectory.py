"""Camera trajectory along the lumen: C3VD-like speed profile, lateral wobble, view wobble, roll.

The camera centre follows a smooth curve offset from the centreline (offset a function of arc
length, kept clear of the wall); it advances along that curve by the planned per-frame steps, so
the centre speeds are the planned ones. The camera looks down the lumen (+z towards a point
ahead on the centreline), with a time-varying wobble and roll (OpenCV axes: +x right, +y down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.data.synth.colon import ColonMesh
from endomd_batch.data.synth.noise import SmoothNoise1D

LOOK_AHEAD_MM = 15.0
WALL_CLEARANCE_MM = 4.0
PATH_STEP_MM = 0.05


@dataclass(frozen=True)
class Trajectory:
    poses: np.ndarray  # (N, 4, 4) camera-to-world, mm
    ell: np.ndarray  # (N,) centreline arc length of each camera station

    @property
    def centres(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def speeds(self) -> np.ndarray:
        """(N-1,) camera centre displacement per frame, mm."""
        return np.linalg.norm(np.diff(self.centres, axis=0), axis=-1)


def plan_steps(rng: np.random.Generator, frames: int, median_mm: float, max_mm: float,
               flush_intervals: list[tuple[int, int]], flush_travel_mm: float | None,
               retreat_mm: float = 0.0, retreat_at: float = 0.6) -> np.ndarray:
    """(frames-1,) signed path length between consecutive frames: log-normal, smooth in time.

    The median over the ordinary steps equals `median_mm`, none exceeds `max_mm`. With
    `flush_travel_mm`, the steps from the last clean frame before each flush to the first clean
    frame after it share that distance equally. With `retreat_mm`, the steps from frame
    `retreat_at`·frames on are negated until the camera has backed up that far (at most as far
    as it had come).
    """
    n = frames - 1
    if n <= 0:
        return np.zeros(0)
    t = np.arange(n, dtype=np.float64)
    sigma = np.log(max_mm / median_mm) / 2.5 if max_mm > median_mm else 0.0
    steps = np.exp(sigma * SmoothNoise1D(rng, 8.0, 150.0, 6)(t))
    fixed = np.zeros(n, dtype=bool)
    if flush_travel_mm is not None:
        for start, stop in flush_intervals:
            lo, hi = max(start - 1, 0), min(stop, n)
            fixed[lo:hi] = True
    free = ~fixed if (~fixed).any() else np.ones(n, dtype=bool)
    steps *= median_mm / np.median(steps[free])
    steps = np.minimum(steps, max_mm)
    if flush_travel_mm is not None:
        for start, stop in flush_intervals:
            lo, hi = max(start - 1, 0), min(stop, n)
            steps[lo:hi] = flush_travel_mm / (stop - start + 1)
    if retreat_mm > 0 and n > 1:
        a = min(int(round(retreat_at * n)), n - 1)
        budget = min(retreat_mm, 0.9 * float(steps[:a].sum()))
        back = np.cumsum(steps[a:])
        b = a + int(np.searchsorted(back, budget)) + 1
        steps[a:b] *= -1.0
    return steps


def reach(steps: np.ndarray) -> float:
    """The farthest path length the camera gets from its start (the total when it only
    advances)."""
    if (steps >= 0).all():
        return float(steps.sum())
    return float(np.concatenate([[0.0], np.cumsum(steps)]).max())


def colon_span(steps: np.ndarray) -> tuple[float, float]:
    """Centreline arc-length range [start, stop] a colon must cover for these steps."""
    total = reach(steps)
    # the offset path can be shorter than the centreline on the inside of bends
    return -25.0, total / 0.8 + 150.0


def build_trajectory(rng: np.random.Generator, colon: ColonMesh, steps: np.ndarray,
                     wobble_mm: float, wobble_deg: float, roll_deg: float) -> Trajectory:
    """Camera-to-world poses of a camera advancing `steps` mm per frame down the lumen."""
    r_off, r_ang = rng.spawn(2)
    total = reach(steps)
    ell_hi = min(colon.ell[-1] - LOOK_AHEAD_MM - 1.0, total / 0.8 + 10.0)
    ell_dense = np.arange(0.0, ell_hi, PATH_STEP_MM)
    c, _, nrm, bin_ = colon.frame_at(ell_dense)
    # lateral offset: smooth in arc length, softly limited to keep the wall at a distance
    ox = SmoothNoise1D(r_off, 25.0, 80.0)(ell_dense)
    oy = SmoothNoise1D(r_off, 25.0, 80.0)(ell_dense)
    off = 0.7 * wobble_mm * np.stack([ox, oy], axis=-1)
    window = int(4.0 / PATH_STEP_MM)
    clear = colon.clearance_at(ell_dense)
    padded = np.pad(clear, window, mode="edge")
    clear = np.lib.stride_tricks.sliding_window_view(padded, 2 * window + 1).min(axis=-1)
    lim = np.maximum(clear - WALL_CLEARANCE_MM, 0.5)[:, None]
    mag = np.linalg.norm(off, axis=-1, keepdims=True)
    off = off / np.sqrt(1.0 + (mag / lim) ** 2)
    path = c + off[:, :1] * nrm + off[:, 1:] * bin_
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    if dist.max() > arc[-1]:
        raise ValueError("colon model too short for the planned trajectory")
    ell_t = np.interp(dist, arc, ell_dense)
    centres = np.stack([np.interp(dist, arc, path[:, i]) for i in range(3)], axis=-1)

    ahead, _, n_t, _ = colon.frame_at(ell_t + LOOK_AHEAD_MM)
    z0 = ahead - centres
    z0 /= np.linalg.norm(z0, axis=-1, keepdims=True)
    x0 = n_t - (n_t * z0).sum(-1, keepdims=True) * z0
    x0 /= np.linalg.norm(x0, axis=-1, keepdims=True)
    y0 = np.cross(z0, x0)
    base = np.stack([x0, y0, z0], axis=-1)  # columns = camera axes in world

    t = np.arange(len(dist), dtype=np.float64)
    pitch = np.deg2rad(wobble_deg) * 0.7 * SmoothNoise1D(r_ang, 120.0, 500.0)(t)
    yaw = np.deg2rad(wobble_deg) * 0.7 * SmoothNoise1D(r_ang, 120.0, 500.0)(t)
    roll = (r_ang.uniform(0.0, 2.0 * np.pi)
            + np.deg2rad(roll_deg) * 0.7 * SmoothNoise1D(r_ang, 200.0, 800.0)(t))
    rot = base @ _rot_z(roll) @ _rot_x(pitch) @ _rot_y(yaw)
    poses = np.zeros((len(t), 4, 4))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = centres
    poses[:, 3, 3] = 1.0
    return Trajectory(poses=poses, ell=ell_t)


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1),
                     np.stack([z, s, c], -1)], -2)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)
