"""gsplat CUDA backend (optional extra `gpu`); gsplat is imported only when this runs on CUDA.

Same outputs as the PyTorch backend within tolerance. Differences that remain: gsplat cuts each
Gaussian at its tile-level 3-sigma bounds instead of per pixel, and clamps alpha at 0.999 instead
of `alpha_max`; both only matter at near-opaque or fringe pixels.
"""

from __future__ import annotations

import functools
import importlib.util

import torch

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.settings import RenderSettings


@functools.lru_cache(maxsize=1)
def gsplat_available() -> bool:
    return importlib.util.find_spec("gsplat") is not None


def render_gsplat(gaussians, camera: Camera, world_to_camera: torch.Tensor,
                  settings: RenderSettings
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """rgb (H,W,3), depth_sum (H,W), alpha (H,W), visible (N,) via gsplat.rasterization."""
    import gsplat  # lazy: CUDA only

    means = gaussians.means
    dev, dt = means.device, means.dtype
    n = means.shape[0]
    scales = gaussians.log_scales.exp().expand(n, 3)
    if gaussians.quats is None:
        quats = torch.zeros(n, 4, device=dev, dtype=dt)
        quats[:, 0] = 1.0
    else:
        quats = gaussians.quats
    # gsplat puts pixel (u, v)'s centre at (u + 0.5, v + 0.5); ours is at (u, v).
    K = torch.tensor(
        [[camera.fx, 0.0, camera.cx + 0.5], [0.0, camera.fy, camera.cy + 0.5], [0.0, 0.0, 1.0]],
        device=dev, dtype=dt,
    )
    colors, alphas, meta = gsplat.rasterization(
        means=means,
        quats=quats,
        scales=scales,
        opacities=torch.sigmoid(gaussians.logit_opacities),
        colors=gaussians.colors,
        viewmats=world_to_camera.to(device=dev, dtype=dt).unsqueeze(0),
        Ks=K.unsqueeze(0),
        width=camera.width,
        height=camera.height,
        near_plane=settings.near_mm,
        far_plane=settings.far_mm,
        eps2d=settings.lowpass_px2,
        packed=False,
        tile_size=settings.gsplat_tile_size_px,
        render_mode="RGB+D",
        rasterize_mode="classic",
    )
    radii = meta["radii"][0]
    visible = (radii > 0).all(dim=-1) if radii.ndim == 2 else radii > 0
    return colors[0, ..., :3], colors[0, ..., 3], alphas[0, ..., 0], visible.detach()
