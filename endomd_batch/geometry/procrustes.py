"""Closed-form weighted rigid alignment (Kabsch/Umeyama) and its robust, reweighted use."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.geometry.se3 import from_rt

# Fewest 3-D pairs a pose is solved from (by Procrustes, or by point-to-plane ICP, where each pair
# constrains one degree of freedom): a rigid motion has six degrees of freedom, and three
# pairs (the closed form's minimum) leave a solve whose robust reweighting cannot reject one.
MIN_PAIRS_FOR_POSE = 6


def weighted_procrustes(
    A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None, with_scale: bool = False
) -> tuple[np.ndarray, float]:
    """T (and scale s) minimising Σ wᵢ ‖Bᵢ − (s·R·Aᵢ + t)‖² in closed form (Eq. 2).

    A, B: (N, 3). Returns (4×4 T with the rotation and translation, s). With with_scale=False
    s = 1 (SE(3)); with_scale=True gives Umeyama's Sim(3) scale.
    """
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    if w is None:
        w = np.ones(len(A))
    w = np.asarray(w, np.float64)
    wsum = w.sum()
    if len(A) < 3 or wsum <= 0:
        raise ValueError("weighted_procrustes needs ≥ 3 points with positive total weight")
    wn = w / wsum
    ca = wn @ A
    cb = wn @ B
    A0 = A - ca
    B0 = B - cb
    H = (A0 * wn[:, None]).T @ B0  # Σ w a bᵀ
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    s = 1.0
    if with_scale:
        var_a = (wn * (A0**2).sum(1)).sum()
        s = float((S * np.diag(D)).sum() / max(var_a, 1e-300))
    t = cb - s * R @ ca
    return from_rt(R, t), s


@dataclass(frozen=True)
class RobustFit:
    T: np.ndarray  # 4×4: maps A-points onto B-points
    residual_mm: np.ndarray  # (N,) ‖B − T·A‖ under the final pose
    weights: np.ndarray  # (N,) final weights (base weight × robust factor)


def robust_procrustes(
    A: np.ndarray,
    B: np.ndarray,
    w: np.ndarray,
    huber_mm: float,
    iterations: int,
) -> RobustFit:
    """Iteratively reweighted Procrustes with Huber weights on the 3-D residual.

    Each round solves the closed form with weights wᵢ·min(1, δ/rᵢ); a handful of rounds removes
    the pull of gross outliers (wrong matches, moving lens artefacts) while inliers keep weight 1.
    """
    w = np.asarray(w, np.float64)
    T, _ = weighted_procrustes(A, B, w)
    for _ in range(iterations):
        r = np.linalg.norm(B - (A @ T[:3, :3].T + T[:3, 3]), axis=1)
        robust = np.minimum(1.0, huber_mm / np.maximum(r, 1e-12))
        T, _ = weighted_procrustes(A, B, w * robust)
    r = np.linalg.norm(B - (A @ T[:3, :3].T + T[:3, 3]), axis=1)
    return RobustFit(T=T, residual_mm=r, weights=w * np.minimum(1.0, huber_mm / np.maximum(r, 1e-12)))


def umeyama_align(est: np.ndarray, gt: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Alignment of estimated positions onto ground truth (for ATE): (T, s) with gt ≈ s·R·est + t."""
    return weighted_procrustes(est, gt, None, with_scale=with_scale)
