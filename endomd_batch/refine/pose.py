"""A frame's pose refined against the static map on the pixels the final masks leave.

The correction is a left perturbation of the world-to-camera transform, exp(ξ)·T, ξ = (ω, τ)
(rotation vector in rad, translation in mm), optimised by Adam on λ_rgb·L1 colour + λ_d·L1 depth
over trusted pixels with valid depth (Eq. 7–8's static terms). The pose of the step with the
lowest residual is kept, so a frame's own residual never rises; the map is held fixed (detached).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from endomd_batch.geometry.camera import Camera
from endomd_batch.slam.mapping_loss import MapView
from endomd_batch.splat.field import Gaussians
from endomd_batch.splat.render import render
from endomd_batch.splat.settings import RenderSettings


@dataclass(frozen=True)
class PoseFit:
    world_to_camera: torch.Tensor  # (4, 4) the kept pose
    loss_before: float
    loss_after: float


def hat(w: torch.Tensor) -> torch.Tensor:
    """(3,) → (3, 3) skew matrix, differentiable."""
    z = torch.zeros((), dtype=w.dtype, device=w.device)
    return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]),
                        torch.stack([-w[1], w[0], z])])


def exp_se3_left(omega: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """4×4 [R(ω) τ; 0 1] with Rodrigues' R (first-order near ω = 0, where it is exact enough
    for the sub-milliradian corrections this fits)."""
    th2 = (omega * omega).sum()
    W = hat(omega)
    th = th2.clamp_min(1e-24).sqrt()
    a = torch.where(th2 > 1e-12, torch.sin(th) / th, 1.0 - th2 / 6.0)
    b = torch.where(th2 > 1e-12, (1.0 - torch.cos(th)) / th2.clamp_min(1e-24), 0.5 - th2 / 24.0)
    R = torch.eye(3, dtype=omega.dtype, device=omega.device) + a * W + b * (W @ W)
    top = torch.cat([R, tau.unsqueeze(1)], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=omega.dtype, device=omega.device)
    return torch.cat([top, bottom], 0)


def _residual(g: Gaussians, camera: Camera, w2c: torch.Tensor, view: MapView,
              weight: torch.Tensor, settings: RenderSettings, lambda_rgb: float,
              lambda_depth: float) -> torch.Tensor:
    out = render(g, camera, w2c, settings)
    m = view.valid & (weight > 0.5) & (out.alpha.detach() > 0.5)
    n = m.sum().clamp_min(1)
    e_rgb = (out.rgb - view.rgb).abs().sum(-1)[m].sum() / (3 * n)
    e_d = (out.depth - view.depth).abs()[m].sum() / n
    return lambda_rgb * e_rgb + lambda_depth * e_d


def downsampled(camera: Camera, view: MapView, weight: torch.Tensor, factor: int
                ) -> tuple[Camera, MapView, torch.Tensor]:
    """The camera, view and trust at 1/`factor` resolution (block means; a block's depth is valid
    only where all its pixels are, and it is trusted only where all are): the pose's residual
    is smooth at that scale, and a render costs ~factor² less."""
    if factor <= 1:
        return camera, view, weight
    f = factor
    h, w = camera.height // f, camera.width // f
    small = Camera(w, h, camera.fx / f, camera.fy / f, (camera.cx + 0.5) / f - 0.5,
                   (camera.cy + 0.5) / f - 0.5)

    def blocks(x: torch.Tensor) -> torch.Tensor:  # (H, W, ...) → (h, w, f·f, ...)
        x = x[: h * f, : w * f]
        x = x.reshape(h, f, w, f, *x.shape[2:]).transpose(1, 2)
        return x.reshape(h, w, f * f, *x.shape[4:])

    valid = blocks(view.valid).all(2)
    depth = torch.where(valid, blocks(view.depth).mean(2), torch.zeros((), dtype=view.depth.dtype))
    out = MapView(rgb=blocks(view.rgb).mean(2), depth=depth, valid=valid,
                  world_to_camera=view.world_to_camera, position=view.position)
    return small, out, blocks(weight).amin(2)


def refine_pose(g: Gaussians, camera: Camera, view: MapView, weight: torch.Tensor,
                settings: RenderSettings, iterations: int, lr_rad: float, lr_mm: float,
                lambda_rgb: float, lambda_depth: float) -> PoseFit:
    """Refine `view.world_to_camera` against the (detached) map `g`; `weight`: (H, W) trust,
    pixels ≤ 0.5 left out."""
    w2c0 = view.world_to_camera.detach()
    omega = torch.zeros(3, dtype=w2c0.dtype, device=w2c0.device, requires_grad=True)
    tau = torch.zeros(3, dtype=w2c0.dtype, device=w2c0.device, requires_grad=True)
    opt = torch.optim.Adam([{"params": [omega], "lr": lr_rad}, {"params": [tau], "lr": lr_mm}])
    best, best_loss, first = w2c0, float("inf"), None
    for _ in range(iterations + 1):
        opt.zero_grad(set_to_none=True)
        w2c = exp_se3_left(omega, tau) @ w2c0
        loss = _residual(g, camera, w2c, view, weight, settings, lambda_rgb, lambda_depth)
        val = float(loss.detach())
        first = val if first is None else first
        if val < best_loss:
            best, best_loss = w2c.detach().clone(), val
        if _ == iterations:
            break
        loss.backward()
        opt.step()
    return PoseFit(best, first, best_loss)
