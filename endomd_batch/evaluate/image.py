"""Image metrics, one definition each. Images are float (H, W, C) in [0, 1].

SSIM is plain single-scale SSIM (Wang et al. 2004) with a Gaussian window (11 px, σ = 1.5 by
default), K1 = 0.01, K2 = 0.03, computed per channel over the window positions fully inside the
image ("valid" filtering) and averaged — the convention of pytorch-msssim's `ssim`.
"""

from __future__ import annotations

import cv2
import numpy as np

PSNR_MSE_FLOOR = 1e-10  # identical images: PSNR is reported as 100 dB, not infinity


def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> float:
    """10·log10(range² / MSE) over every pixel and channel."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"psnr of images of different shapes {a.shape} and {b.shape}")
    mse = max(float(np.mean((a - b) ** 2)), PSNR_MSE_FLOOR)
    return float(10.0 * np.log10(data_range**2 / mse))


def gaussian_window(size: int, sigma: float) -> np.ndarray:
    """Normalised 1-D Gaussian of `size` taps (float64)."""
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 1.0, window_px: int = 11,
         sigma_px: float = 1.5) -> float:
    """Mean SSIM of two (H, W) or (H, W, C) images; both sides must be ≥ window_px."""
    x = np.asarray(a, np.float64)
    y = np.asarray(b, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"ssim of images of different shapes {x.shape} and {y.shape}")
    if min(x.shape[:2]) < window_px:
        raise ValueError(f"ssim needs images of at least {window_px} px, got {x.shape[:2]}")
    g = gaussian_window(window_px, sigma_px)
    h = window_px // 2

    def blur(t: np.ndarray) -> np.ndarray:
        # separable, per channel (OpenCV's float64 filter: ~10x torch's grouped conv2d here);
        # the crop keeps the window positions fully inside the image, where the border rule
        # never enters (a window of even size is cut like conv2d's "valid": h..h+H-size)
        out = cv2.sepFilter2D(t, cv2.CV_64F, g, g, anchor=(h, h), borderType=cv2.BORDER_REFLECT)
        return out[h:h + t.shape[0] - window_px + 1, h:h + t.shape[1] - window_px + 1]

    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x**2
    syy = blur(y * y) - mu_y**2
    sxy = blur(x * y) - mu_x * mu_y
    cs = (2 * sxy + c2) / (sxx + syy + c2)
    lum = (2 * mu_x * mu_y + c1) / (mu_x**2 + mu_y**2 + c1)
    return float((lum * cs).mean())


def ssim_description(window_px: int, sigma_px: float) -> str:
    return (f"plain single-scale SSIM, Gaussian window {window_px} px, sigma {sigma_px}, "
            "K1=0.01 K2=0.03, valid window positions, mean over channels and pixels")


def mask_scores(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Pooled IoU / F1 / precision / recall of boolean masks (any shape; pooled over all)."""
    pred = np.asarray(pred, bool)
    truth = np.asarray(truth, bool)
    tp = int(np.sum(pred & truth))
    fp = int(np.sum(pred & ~truth))
    fn = int(np.sum(~pred & truth))
    union = tp + fp + fn
    return {
        "iou": tp / union if union else None,
        "f1": 2 * tp / (2 * tp + fp + fn) if union else None,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / (tp + fn) if tp + fn else None,
        "tp": tp, "fp": fp, "fn": fn,
    }
