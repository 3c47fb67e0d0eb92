"""Trajectory metrics. ATE = RMSE of camera centres after SE(3) Umeyama alignment (no scale).

RPE between consecutive frames: E_i = (Q_i⁻¹ Q_{i+1})⁻¹ (P_i⁻¹ P_{i+1}) with Q the ground truth and
P the estimate (camera-to-world), reported as its translation (mm) and rotation angle (deg).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.geometry.procrustes import umeyama_align


@dataclass(frozen=True)
class AteResult:
    rmse_mm: float
    mean_mm: float
    median_mm: float
    max_mm: float
    errors_mm: np.ndarray  # (N,) per-frame camera-centre error after alignment
    alignment: np.ndarray  # 4×4 SE(3): gt ≈ alignment · est
    scale: float


def ate(est_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = False) -> AteResult:
    """Align the estimated camera centres onto ground truth (Umeyama) and measure what is left."""
    est = np.asarray(est_c2w, np.float64)[:, :3, 3]
    gt = np.asarray(gt_c2w, np.float64)[:, :3, 3]
    if len(est) != len(gt):
        raise ValueError("ate needs one ground-truth pose per estimated pose")
    T, s = umeyama_align(est, gt, with_scale=with_scale)
    aligned = s * est @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(aligned - gt, axis=1)
    return AteResult(float(np.sqrt(np.mean(err**2))), float(err.mean()), float(np.median(err)),
                     float(err.max()), err, T, float(s))


def ate_rmse_mm(est_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = False) -> float:
    """RMSE (mm) of camera centres after aligning the estimate onto ground truth."""
    return ate(est_c2w, gt_c2w, with_scale).rmse_mm


def position_errors_mm(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray:
    """Per-frame camera-centre error after the same SE(3) alignment as ATE."""
    return ate(est_c2w, gt_c2w).errors_mm


def rpe(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive pair (i, i+1): RPE translation (mm) and rotation (deg); both (N−1,)."""
    P = np.asarray(est_c2w, np.float64)
    Q = np.asarray(gt_c2w, np.float64)
    dP = np.linalg.inv(P[:-1]) @ P[1:]
    dQ = np.linalg.inv(Q[:-1]) @ Q[1:]
    E = np.linalg.inv(dQ) @ dP
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return trans, np.degrees(np.arccos(cos))


def associate(ts_est: np.ndarray, ts_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into est, into gt) of the frames both trajectories have (same timestamp)."""
    common, i_est, i_gt = np.intersect1d(np.round(ts_est, 6), np.round(ts_gt, 6),
                                         return_indices=True)
    return i_est, i_gt
