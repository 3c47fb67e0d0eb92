"""Settings of the splat layer: rendering, Gaussian fields, densification and pruning.

Mounted in the root config at the keys `render`, `field`, `densify`, `prune`. Every threshold is a
named, documented field; units are in the names (`_mm`, `_px`).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from endomd_batch.settings_base import Section


class RenderSettings(Section):
    """How Gaussians are projected and composited (paper sec. 3.2; 3DGS EWA splatting)."""

    backend: Literal["auto", "torch", "cpp", "gsplat"] = Field(
        "auto",
        description="Rasterizer: 'torch' (pure PyTorch, CPU and CUDA, the reference), 'cpp' (the "
        "fused C++ CPU kernel built by scripts/setup.sh; CPU only), 'gsplat' (CUDA only, needs "
        "the optional gsplat package), 'auto' = cpp on the CPU when the kernel builds/loads "
        "(else torch, said once), gsplat on a CUDA device when it is installed, else torch.",
    )
    tile_size_px: int = Field(
        8, ge=2, le=64,
        description="Side of the square pixel tiles the PyTorch and cpp backends bin Gaussians "
        "into. Smaller tiles evaluate fewer empty Gaussian-pixel pairs; 8 is fastest on CPU.",
    )
    gsplat_tile_size_px: int = Field(16, ge=2, le=64, description="Tile side for gsplat.")
    near_mm: float = Field(
        1.0, gt=0, description="Gaussians whose camera z is at or below this are culled (mm)."
    )
    far_mm: float = Field(
        1.0e4, gt=0, description="Gaussians whose camera z is beyond this are culled (mm)."
    )
    lowpass_px2: float = Field(
        0.3, ge=0,
        description="Low-pass dilation added to the diagonal of every projected 2D covariance "
        "(EWA anti-aliasing, px^2), as in 3DGS and gsplat's eps2d.",
    )
    alpha_min: float = Field(
        1.0 / 255.0, gt=0, lt=1,
        description="A Gaussian whose alpha at a pixel is below this is skipped there (as the "
        "CUDA renderers).",
    )
    alpha_max: float = Field(
        0.99, gt=0, lt=1, description="Per-Gaussian alpha is clamped to at most this."
    )
    transmittance_min: float = Field(
        1.0e-4, gt=0, lt=1,
        description="Front-to-back compositing of a pixel stops before the Gaussian that would "
        "take its transmittance below this (early termination of the CUDA renderers).",
    )
    cutoff_sigma: float = Field(
        3.0, gt=0,
        description="A Gaussian is evaluated only within this Mahalanobis radius of its centre "
        "(the 3-sigma extent of the CUDA renderers), per pixel so the image does not depend on "
        "the tile size; inf keeps every pixel where alpha >= alpha_min.",
    )
    chunk_elements: int = Field(
        1 << 18, ge=1024,
        description="PyTorch backend: at most this many (tile pixel x Gaussian) pairs are "
        "evaluated at once; bounds the working memory (about 40 bytes per element).",
    )
    chunk_gaussians: int = Field(
        64, ge=1,
        description="PyTorch backend: tiles walk their depth-sorted lists this many Gaussians at "
        "a time and leave once all their pixels have terminated (smaller: earlier exit, more "
        "overhead).",
    )
    cache_elements: int = Field(
        1 << 22, ge=0,
        description="PyTorch backend: forward keeps the weights of up to this many (pixel x "
        "Gaussian) pairs (16 bytes each) for backward instead of recomputing them; 0 always "
        "recomputes (least memory).",
    )
    depth_alpha_min: float = Field(
        1.0e-6, gt=0,
        description="Expected depth = accumulated depth / alpha where alpha exceeds this, else 0.",
    )
    light_falloff_exponent: float = Field(
        0.0, ge=0.0, le=4.0,
        description="The endoscope's light sits at the camera, so a surface point's brightness "
        "changes with its distance d from it: the static field's colours are rendered times "
        "(light_reference_mm / d)^exponent (0: off, colours as stored). Radiance falls as 1/d^2; "
        "an sRGB-encoded image sees about d^-0.9.",
    )
    light_reference_mm: float = Field(
        20.0, gt=0.0, description="Distance at which stored static colours are rendered as is."
    )
    light_cosine_exponent: float = Field(
        0.0, ge=0.0, le=4.0,
        description="Lambert's law for the light at the camera: irradiance is cos(θ)/d^2, θ the "
        "angle between the ray to the light and the surface normal. With an exponent k_c > 0 the "
        "static field stores a normal per Gaussian, taken from the observed depth it was "
        "densified from (edge-aware; never optimised), and renders its colour times "
        "max(cos θ, light_cosine_min)^k_c. 0: off. With light_falloff_exponent k for 1/d^2, the "
        "consistent value is k/2.",
    )
    light_cosine_min: float = Field(
        0.1, gt=0.0, le=1.0,
        description="Floor of cos θ in the shading (light scattered by the surrounding wall still "
        "reaches a grazing surface); where the observed depth implies a surface steeper than "
        "this at densification, it is taken as an occlusion edge and the Gaussian gets no normal "
        "(unshaded from every pose, so shading steps from min^k to 1 at that angle). The cosine "
        "is |n·ray|: a surface seen from behind is lit as from the front (never, inside a "
        "tube).",
    )
    background_rgb: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="Colour behind the static field: rgb += (1 - alpha_static) * background.",
    )


class FieldSettings(Section):
    """Parameterisation of a Gaussian field and its Adam optimiser."""

    isotropic: bool = Field(
        True,
        description="One log-scale per Gaussian and no rotation (EndoGSLAM); False: three "
        "log-scales and a quaternion.",
    )
    lr_means_mm: float = Field(1.0e-2, ge=0, description="Adam learning rate of the means (mm).")
    lr_log_scales: float = Field(1.0e-3, ge=0, description="Adam learning rate of log-scales.")
    lr_quats: float = Field(1.0e-3, ge=0, description="Adam learning rate of the quaternions.")
    lr_logit_opacities: float = Field(
        5.0e-2, ge=0, description="Adam learning rate of the opacity logits."
    )
    lr_colors: float = Field(2.5e-3, ge=0, description="Adam learning rate of the RGB colours.")
    adam_beta1: float = Field(0.9, ge=0, lt=1, description="Adam first-moment decay.")
    adam_beta2: float = Field(0.999, ge=0, lt=1, description="Adam second-moment decay.")
    adam_eps: float = Field(1.0e-15, gt=0, description="Adam denominator epsilon.")


class DensifySettings(Section):
    """Adding Gaussians from an RGB-D frame where the map does not explain it."""

    silhouette_max: float = Field(
        0.5, ge=0, le=1,
        description="A pixel whose rendered static silhouette is below this gets a new Gaussian.",
    )
    depth_error_median_factor: float = Field(
        50.0, gt=0,
        description="A pixel whose rendered depth lies behind the observed depth by more than this "
        "times the median absolute depth error (and depth_error_min_mm) gets a new Gaussian.",
    )
    depth_error_min_mm: float = Field(
        0.0, ge=0, description="Floor of the depth-disagreement threshold (mm)."
    )
    min_depth_mm: float = Field(0.5, ge=0, description="Observed depth below this is invalid (mm).")
    max_depth_mm: float = Field(
        100.0, gt=0, description="Observed depth at or above this is invalid (mm; C3VD clips at 100)."
    )
    pixel_stride_px: int = Field(
        1, ge=1, description="Only every stride-th pixel in u and v is a densification candidate."
    )
    max_new_gaussians: int = Field(
        100_000, ge=0, description="At most this many Gaussians are added per frame (an even subsample)."
    )
    scale_factor: float = Field(
        1.0, gt=0,
        description="Initial scale = factor * stride * depth / mean focal: a new Gaussian covers "
        "about the pixels it stands for.",
    )
    initial_opacity: float = Field(
        0.5, gt=0, lt=1, description="Opacity of a new Gaussian."
    )


class PruneSettings(Section):
    """Removing Gaussians that no longer contribute or have grown implausibly large."""

    min_opacity: float = Field(
        0.005, ge=0, lt=1, description="Gaussians with opacity below this are removed."
    )
    max_scale_mm: float = Field(
        10.0, gt=0,
        description="Gaussians whose largest scale (1 sigma) exceeds this are removed (mm; a colon "
        "lumen is about 50 mm across; inf disables).",
    )
