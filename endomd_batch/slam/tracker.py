"""Transient-aware tracking against a reference keyframe (Eq. 1–2) and its statistics.

Matches are lifted with both depth maps to 3-D pairs (A_i in the current camera, B_i in the
keyframe camera); weights w_i' = w_i · max(1 − α^t_{t−1}(u_i), 0)^γ; the relative pose T_tk
(current → keyframe camera) by Huber-reweighted closed-form Procrustes.

ρ_t is defined so that it separates blind from clean frames: the number of pairs consistent
with the solved pose (3-D residual < max(inlier_mm, inlier_depth_fraction·z)) divided by the
number of correspondences the matcher *attempted* at pixels with valid current depth. A flushed
frame yields few forward–backward-consistent matches and those few disagree, so ρ → 0, while a
clean frame keeps most of its grid (ρ ≈ 0.8–0.95 on clean synthetic frames). N_valid is the
number of depth-valid pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.config.models import TrackingSettings
from endomd_batch.geometry.procrustes import robust_procrustes
from endomd_batch.matching.base import Matches


@dataclass(frozen=True)
class DepthView:
    """The depth of one frame as the tracker needs it."""

    depth: np.ndarray  # (H, W) float32 mm, 0 invalid
    valid: np.ndarray  # (H, W) bool


@dataclass(frozen=True)
class TrackResult:
    T_cur_to_ref: np.ndarray  # 4×4, maps current-camera points into the reference camera
    rho: float
    n_valid: int
    n_inliers: int
    median_residual_mm: float
    solved: bool  # False when too few pairs to solve (T is the identity then)


def backproject(uv: np.ndarray, view: DepthView, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (N, 3) at pixels uv (depth at the nearest pixel) and their validity."""
    h, w = view.depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(np.intp), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.intp), 0, h - 1)
    z = view.depth[v, u].astype(np.float64)
    ok = view.valid[v, u] & (z > 0)
    pts = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    return pts, ok


def transient_weights(uv: np.ndarray, alpha_t: np.ndarray | None, gamma: float) -> np.ndarray:
    """m(u) = max(1 − α^t(u), 0)^γ at the pixels uv; ones before the transient field exists."""
    if alpha_t is None:
        return np.ones(len(uv))
    h, w = alpha_t.shape
    u = np.clip(np.rint(uv[:, 0]).astype(np.intp), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.intp), 0, h - 1)
    return np.maximum(1.0 - alpha_t[v, u].astype(np.float64), 0.0) ** gamma


def attempted_valid(matches: Matches, cur: DepthView, grid_step_px: int) -> int:
    """Grid samples the matcher tried where the current frame has valid depth (ρ's denominator)."""
    s = grid_step_px
    return int(cur.valid[s // 2 :: s, s // 2 :: s].sum())


def track(
    matches: Matches,
    cur: DepthView,
    ref: DepthView,
    K: np.ndarray,
    settings: TrackingSettings,
    grid_step_px: int,
    transient_alpha: np.ndarray | None = None,
    min_pairs: int = 6,
) -> TrackResult:
    """Solve T_tk from matches current → reference and report ρ_t and N_valid (Eq. 1–3)."""
    A, ok_a = backproject(matches.uv_cur, cur, K)
    B, ok_b = backproject(matches.uv_ref, ref, K)
    ok = ok_a & ok_b
    n_valid = int(ok.sum())
    denom = max(attempted_valid(matches, cur, grid_step_px), 1)
    w = matches.conf.astype(np.float64) * transient_weights(
        matches.uv_cur, transient_alpha, settings.transient_gamma
    )
    use = ok & (w > 0)
    if use.sum() < min_pairs:
        return TrackResult(np.eye(4), 0.0, n_valid, 0, float("inf"), solved=False)
    fit = robust_procrustes(A[use], B[use], w[use], settings.huber_mm, settings.robust_iterations)
    # ρ over all depth-valid pairs (transient-masked ones included: a frame whose matches lie on
    # lens artefacts is not a reliable frame)
    T = fit.T
    res = np.linalg.norm(B[ok] - (A[ok] @ T[:3, :3].T + T[:3, 3]), axis=1)
    thr = np.maximum(settings.inlier_mm, settings.inlier_depth_fraction * A[ok, 2])
    inl = res < thr
    return TrackResult(
        T_cur_to_ref=T,
        rho=float(inl.sum() / denom),
        n_valid=n_valid,
        n_inliers=int(inl.sum()),
        median_residual_mm=float(np.median(res)) if res.size else float("inf"),
        solved=True,
    )
