"""Settings of the evaluation stage (`evaluation:` in a config)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from endomd_batch.settings_base import Section


class EvaluationSettings(Section):
    """How `evaluate` computes its figures; nothing here changes what the SLAM does."""

    lpips_weights: Path | None = Field(
        None,
        description="Local LPIPS weights (a safetensors or torch state-dict file of the AlexNet "
        "LPIPS model: backbone `features.*` and linear heads `lin0..lin4`). Never downloaded: "
        "without it LPIPS is reported as unavailable.",
    )
    mask_threshold: float = Field(
        0.5, gt=0.0, lt=1.0,
        description="The exported transient alpha at or above this counts as transient when "
        "compared with ground-truth masks (IoU/F1).",
    )
    render_stride_frames: int = Field(
        1, ge=1, le=10_000,
        description="Image metrics (PSNR, SSIM, LPIPS, depth RMSE) on every N-th processed frame.",
    )
    ssim_window_px: int = Field(11, ge=3, le=63, description="SSIM Gaussian window size (odd).")
    ssim_sigma_px: float = Field(1.5, gt=0.0, le=16.0, description="SSIM Gaussian window σ.")
    strip_frames: int = Field(
        4, ge=1, le=32, description="Frames shown in the render strip of a sequence's figures."
    )
