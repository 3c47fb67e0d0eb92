"""Trajectory metrics. ATE = RMSE of camera centres after SE(3) Umeyama alignment (no scale)."""

from __future__ import annotations

import numpy as np

from endomd_batch.geometry.procrustes import umeyama_align


def ate_rmse_mm(est_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = False) -> float:
    """RMSE (mm) of camera centres after aligning the estimate onto ground truth."""
    est = est_c2w[:, :3, 3]
    gt = gt_c2w[:, :3, 3]
    T, s = umeyama_align(est, gt, with_scale=with_scale)
    aligned = s * est @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((aligned - gt) ** 2, axis=1))))


def position_errors_mm(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray:
    """Per-frame camera-centre error after the same SE(3) alignment as ATE."""
    est = est_c2w[:, :3, 3]
    gt = gt_c2w[:, :3, 3]
    T, _ = umeyama_align(est, gt)
    return np.linalg.norm(est @ T[:3, :3].T + T[:3, 3] - gt, axis=1)
