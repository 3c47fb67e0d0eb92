"""Transient-aware tracking against a reference keyframe (Eq. 1–2) and its statistics.

Matches are lifted with both depth maps to 3-D pairs (A_i in the current camera, B_i in the
keyframe camera); weights w_i' = w_i · max(1 − α^t_{t−1}(u_i), 0)^γ; the relative pose T_tk
(current → keyframe camera) by Huber-reweighted closed-form Procrustes.

ρ_t is defined so that it separates blind from clean frames whatever the overlap:

    ρ_t = n_inliers / max(n_overlap, N_valid)

n_inliers: depth-valid pairs consistent with the solved pose (3-D residual below
max(inlier_mm, inlier_depth_fraction·z)). n_overlap: the matcher's grid samples with valid
current depth that, moved by the solved pose, land inside the reference view on valid,
unoccluded reference depth — the correspondences that *could* have been found. N_valid:
depth-valid pairs. A flushed frame yields few consistent matches over a full overlap (ρ → 0); a
clean frame with half the view in common keeps most of its overlap (ρ ≈ 0.8); a wrong pose with
a tiny overlap cannot score high because the denominator is at least N_valid; matches stuck to
camera-attached artefacts agree with "no motion", over which the overlap is the whole view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.geometry import pinhole
from endomd_batch.geometry.procrustes import MIN_PAIRS_FOR_POSE, robust_procrustes
from endomd_batch.matching.base import Matches
from endomd_batch.slam.settings import TrackingSettings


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
    n_overlap: int
    median_residual_mm: float
    solved: bool  # False when too few pairs to solve (T is the identity then)


# A match's four depth neighbours (one pixel apart) must agree within this fraction of the
# nearest: on a wall they differ far less, across a fold's silhouette by more, and a point
# interpolated across that step would lie on neither surface.
DEPTH_EDGE_REL_TOL = 0.05


def sample_depth(view: DepthView, uv: np.ndarray, edge_rel_tol: float = DEPTH_EDGE_REL_TOL
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Depth at sub-pixel positions: bilinear where the 4 neighbours are valid and agree within
    `edge_rel_tol`, else invalid (a match on a depth edge has no well-defined 3-D point)."""
    h, w = view.depth.shape
    x = np.clip(uv[:, 0].astype(np.float64), 0, w - 1)
    y = np.clip(uv[:, 1].astype(np.float64), 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.intp), w - 2) if w > 1 else np.zeros(len(x), np.intp)
    y0 = np.minimum(np.floor(y).astype(np.intp), h - 2) if h > 1 else np.zeros(len(y), np.intp)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    d = view.depth
    z4 = np.stack([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]], 1).astype(np.float64)
    v4 = np.stack([view.valid[y0, x0], view.valid[y0, x1], view.valid[y1, x0], view.valid[y1, x1]], 1)
    w4 = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    z = (z4 * w4).sum(1)
    zmin, zmax = z4.min(1), z4.max(1)
    ok = v4.all(1) & (zmin > 0) & (zmax - zmin <= edge_rel_tol * zmin)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
    return z, ok & inside


def backproject(uv: np.ndarray, view: DepthView, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (N, 3) at pixels uv (bilinear depth, see sample_depth) and their validity."""
    z, ok = sample_depth(view, uv)
    # K's own float64 scalars: the float32 match coordinates are lifted in float64
    return pinhole.backproject(uv[:, 0], uv[:, 1], z, *pinhole.intrinsics_entries(K)), ok


def overlap_count(cur: DepthView, ref: DepthView, T_cur_to_ref: np.ndarray, K: np.ndarray,
                  grid_step_px: int, occlusion_rel_tol: float) -> int:
    """Grid samples of the current frame that T maps onto valid, unoccluded reference depth."""
    s = grid_step_px
    h, w = cur.depth.shape
    v, u = np.mgrid[s // 2 : h : s, s // 2 : w : s]
    u, v = u.ravel(), v.ravel()
    ok = cur.valid[v, u]
    u, v = u[ok].astype(np.float64), v[ok].astype(np.float64)
    z = cur.depth[v.astype(np.intp), u.astype(np.intp)].astype(np.float64)
    intrinsics = pinhole.intrinsics_entries(K)
    p = pinhole.backproject(u, v, z, *intrinsics)
    q = p @ T_cur_to_ref[:3, :3].T + T_cur_to_ref[:3, 3]
    front = q[:, 2] > pinhole.MIN_Z_MM
    q = q[front]
    ur, vr = pinhole.project(q[:, 0], q[:, 1], q[:, 2], *intrinsics)
    iu, iv = np.rint(ur).astype(np.intp), np.rint(vr).astype(np.intp)
    inside = (iu >= 0) & (iv >= 0) & (iu < ref.depth.shape[1]) & (iv < ref.depth.shape[0])
    iu, iv, qz = iu[inside], iv[inside], q[inside, 2]
    zr = ref.depth[iv, iu]
    visible = ref.valid[iv, iu] & (np.abs(zr - qz) <= occlusion_rel_tol * qz)
    return int(visible.sum())


def transient_weights(uv: np.ndarray, alpha_t: np.ndarray | None, gamma: float) -> np.ndarray:
    """m(u) = max(1 − α^t(u), 0)^γ at the pixels uv; ones before the transient field exists.

    Floored at MIN_TRANSIENT_WEIGHT: the weighted solve is invariant to a common scale, so a
    frame whose predecessor was covered entirely (the last frame of a flush) is solved with
    near-uniform weights instead of not at all, while any pixel the field marks as transient
    still counts for nothing beside an unmasked one.
    """
    if alpha_t is None:
        return np.ones(len(uv))
    h, w = alpha_t.shape
    u = np.clip(np.rint(uv[:, 0]).astype(np.intp), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.intp), 0, h - 1)
    m = np.maximum(1.0 - alpha_t[v, u].astype(np.float64), 0.0) ** gamma
    return np.maximum(m, MIN_TRANSIENT_WEIGHT)


MIN_TRANSIENT_WEIGHT = 1e-6


def track(
    matches: Matches,
    cur: DepthView,
    ref: DepthView,
    K: np.ndarray,
    settings: TrackingSettings,
    grid_step_px: int,
    transient_alpha: np.ndarray | None = None,
    min_pairs: int = MIN_PAIRS_FOR_POSE,
) -> TrackResult:
    """Solve T_tk from matches current → reference and report ρ_t and N_valid (Eq. 1–3)."""
    A, ok_a = backproject(matches.uv_cur, cur, K)
    B, ok_b = backproject(matches.uv_ref, ref, K)
    ok = ok_a & ok_b
    n_valid = int(ok.sum())
    w = matches.conf.astype(np.float64) * transient_weights(
        matches.uv_cur, transient_alpha, settings.transient_gamma
    )
    use = ok & (w > 0)
    if use.sum() < min_pairs:
        return TrackResult(np.eye(4), 0.0, n_valid, 0, 0, float("inf"), solved=False)
    fit = robust_procrustes(A[use], B[use], w[use], settings.huber_mm, settings.robust_iterations)
    # ρ over all depth-valid pairs (transient-masked ones included: a frame whose matches lie on
    # lens artefacts is not a reliable frame)
    T = fit.T
    res = np.linalg.norm(B[ok] - (A[ok] @ T[:3, :3].T + T[:3, 3]), axis=1)
    thr = np.maximum(settings.inlier_mm, settings.inlier_depth_fraction * A[ok, 2])
    inl = res < thr
    n_overlap = overlap_count(cur, ref, T, K, grid_step_px, settings.occlusion_rel_tol)
    return TrackResult(
        T_cur_to_ref=T,
        rho=float(inl.sum() / max(n_overlap, n_valid, 1)),
        n_valid=n_valid,
        n_inliers=int(inl.sum()),
        n_overlap=n_overlap,
        median_residual_mm=float(np.median(res)) if res.size else float("inf"),
        solved=True,
    )
