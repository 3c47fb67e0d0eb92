"""Projective point-to-plane ICP of a depth map against a reference depth map.

Used to align a frame with a view rendered from the map: depth does not change with the
endoscope's moving light, while colour does (a wall seen from afar is dark, close up bright), so
after a long blind interval geometry aligns where appearance no longer matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.geometry import pinhole
from endomd_batch.geometry.procrustes import MIN_PAIRS_FOR_POSE
from endomd_batch.geometry.se3 import exp_so3, from_rt

# The pair distance gate shrinks by this factor per step (coarse to fine) down to a floor of
# this many inlier thresholds, so pairs still off by a few residuals keep pulling.
_GATE_SHRINK = 0.8
_GATE_FLOOR_INLIERS = 3


@dataclass(frozen=True)
class IcpResult:
    T: np.ndarray  # source camera → reference camera
    n_pairs: int  # pairs used in the last iteration
    n_inliers: int  # pairs with point-to-plane residual below the inlier threshold
    n_overlap: int  # source samples that landed on valid reference depth
    rmse_mm: float


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 camera-frame point of every pixel of a z-depth map."""
    v, u = pinhole.pixel_grid(*depth.shape)
    return pinhole.backproject(u, v, depth.astype(np.float64), *pinhole.intrinsics_entries(K))


def normals_from_points(P: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel normals from central differences of the point map; invalid at edges/holes.

    Not `splat.render.depth_normals` (one-sided differences 2 px apart toward the flatter side,
    float32 torch, for the light's shading): a point-to-plane pair needs a plane that fits the
    surface on both sides of the pixel, so a pixel with any of its four neighbours missing gets
    no normal (no pair) rather than a one-sided one, in float64 like the rest of the solve.
    Using the shading estimator here would change every ICP result (relocalization against the
    map), so the two stay apart.
    """
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = valid.copy()
    ok[:, [0, -1]] = False
    ok[[0, -1]] = False
    ok[1:-1, 1:-1] &= valid[2:, 1:-1] & valid[:-2, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2]
    ok &= norm[..., 0] > 1e-9
    n = n / np.maximum(norm, 1e-12)
    # orient towards the camera
    flip = (n * P).sum(-1) > 0
    n[flip] *= -1
    return n, ok


def icp_point_to_plane(
    src_depth: np.ndarray,
    src_valid: np.ndarray,
    ref_depth: np.ndarray,
    ref_valid: np.ndarray,
    K: np.ndarray,
    T_init: np.ndarray,
    iterations: int = 12,
    step_px: int = 2,
    max_dist_mm: float = 2.0,
    inlier_mm: float = 0.3,
) -> IcpResult:
    """Refine T (source → reference camera) by Gauss–Newton point-to-plane steps."""
    intrinsics = pinhole.intrinsics_entries(K)
    Pref = depth_to_points(ref_depth, K)
    Nref, nok = normals_from_points(Pref, ref_valid)
    h, w = ref_depth.shape
    s = step_px
    src_pts = depth_to_points(src_depth, K)[s // 2 :: s, s // 2 :: s][src_valid[s // 2 :: s, s // 2 :: s]]
    T = T_init.copy()
    dist = max_dist_mm
    res_used = np.zeros(0)
    n_pairs = n_inliers = n_overlap = 0
    for it in range(iterations + 1):
        q = src_pts @ T[:3, :3].T + T[:3, 3]
        front = q[:, 2] > pinhole.MIN_Z_MM
        uf, vf = pinhole.project(q[:, 0], q[:, 1], np.where(front, q[:, 2], 1), *intrinsics)
        u, v = np.rint(uf).astype(np.intp), np.rint(vf).astype(np.intp)
        inside = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        qi, ui, vi = q[inside], u[inside], v[inside]
        okn = nok[vi, ui]
        n_overlap = int(ref_valid[vi, ui].sum())
        qi, ui, vi = qi[okn], ui[okn], vi[okn]
        p_ref = Pref[vi, ui]
        n_ref = Nref[vi, ui]
        d = qi - p_ref
        close = np.linalg.norm(d, axis=1) < dist
        r = (d * n_ref).sum(1)
        n_pairs = int(close.sum())
        n_inliers = int((close & (np.abs(r) < inlier_mm)).sum())
        res_used = r[close]
        if it == iterations or n_pairs < MIN_PAIRS_FOR_POSE:
            break
        A = np.concatenate([np.cross(qi[close], n_ref[close]), n_ref[close]], 1)
        b = -r[close]
        # Huber weights on the point-to-plane residual
        wts = np.minimum(1.0, inlier_mm / np.maximum(np.abs(r[close]), 1e-9))
        H = (A * wts[:, None]).T @ A + 1e-9 * np.eye(6)
        x = np.linalg.solve(H, (A * wts[:, None]).T @ b)
        T = from_rt(exp_so3(x[:3]), x[3:]) @ T
        dist = max(inlier_mm * _GATE_FLOOR_INLIERS, dist * _GATE_SHRINK)
    rmse = float(np.sqrt(np.mean(res_used**2))) if res_used.size else float("inf")
    return IcpResult(T, n_pairs, n_inliers, n_overlap, rmse)
