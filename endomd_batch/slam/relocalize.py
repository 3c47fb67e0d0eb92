"""Recovery of a frame the reference keyframe does not track (Eq. 4 and its extensions).

Relocalization tries up to |C_t| keyframes retrieved by global descriptor and, once the view is
usable again, the best of the views rendered from the static map along the motion prior's path
(after a long blind interval the camera has moved on, pre-flush keyframes overlap too little,
but the map holds the colon ahead of them); the hypothesis with the highest ρ is accepted only
if it passes the gate. The chain of frames tracked reliably against their predecessors is the
fallback: once it is long enough, the loop re-anchors on it (slam/system.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.geometry.icp import icp_point_to_plane
from endomd_batch.geometry.procrustes import MIN_PAIRS_FOR_POSE
from endomd_batch.geometry.se3 import inv
from endomd_batch.slam.mapper import StaticMapper
from endomd_batch.slam.settings import MemorySettings, TrackingSettings
from endomd_batch.slam.tracker import DepthView, TrackResult


@dataclass(frozen=True)
class Candidate:
    """A pose hypothesis for the current frame and the track that supports it."""

    pose: np.ndarray  # camera-to-world
    result: TrackResult


@dataclass(frozen=True)
class Relocalization:
    accepted: Candidate | None  # the best hypothesis, when it passes the gate
    best: Candidate | None  # the hypothesis the gate judged (None: nothing was tried)


def track_map_view(mapper: StaticMapper, pose: np.ndarray, dv: DepthView, K: np.ndarray,
                   mem: MemorySettings, trk: TrackingSettings, step_px: int) -> Candidate:
    """Render the static map at `pose` and align the frame's depth to the rendered depth
    (point-to-plane ICP, sampling every `step_px` pixels as the matcher's grid does).
    ρ = ICP inliers / max(overlap, pairs), as for matches."""
    w2c = torch.from_numpy(inv(pose)).to(mapper.device, torch.float32)
    out = mapper.render(w2c)
    depth = out.depth.cpu().numpy().astype(np.float32)
    valid = (out.alpha.cpu().numpy() > mem.render_min_alpha) & (depth > 0)
    r = icp_point_to_plane(dv.depth, dv.valid, depth, valid, K, np.eye(4),
                           iterations=mem.icp_iterations, step_px=step_px,
                           max_dist_mm=mem.icp_max_distance_mm, inlier_mm=trk.inlier_mm)
    rho = r.n_inliers / max(r.n_overlap, r.n_pairs, 1)
    res = TrackResult(r.T, rho, r.n_pairs, r.n_inliers, r.n_overlap, r.rmse_mm,
                      solved=r.n_pairs >= MIN_PAIRS_FOR_POSE)
    return Candidate(pose @ r.T, res)


def best_solved(candidates: list[Candidate]) -> Candidate | None:
    """The hypothesis with the highest ρ among the solved ones (the first on a tie), or None:
    of the map views (one joins the keyframes' hypotheses), and of all of them (Eq. 4)."""
    solved = [c for c in candidates if c.result.solved]
    return max(solved, key=lambda c: c.result.rho) if solved else None


def choose(candidates: list[Candidate], passes_gate: Callable[[TrackResult], bool]
           ) -> Relocalization:
    """Eq. 4: the solved hypothesis with the highest ρ, accepted if it passes the gate. When
    none is solved, the one the gate judged is the first (the best-retrieved keyframe's)."""
    best = best_solved(candidates)
    if best is None:
        return Relocalization(None, candidates[0] if candidates else None)
    return Relocalization(best if passes_gate(best.result) else None, best)


def extend_chain(chain: list[tuple[int, np.ndarray]], idx: int, step: TrackResult,
                 reliable: bool) -> list[tuple[int, np.ndarray]]:
    """The chain of mutually reliable frames after frame `idx` tracked against frame idx − 1
    (`step`; `reliable`: it passed the gate): extended by the frame, or reset."""
    if not reliable:
        return []
    base = chain or [(idx - 1, np.eye(4))]
    return base + [(idx, base[-1][1] @ step.T_cur_to_ref)]
