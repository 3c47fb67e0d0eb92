"""The fused kernel's EWA projection: `project` in one C++ pass, with its backward by hand.

The same contract and operations as `project.project` (the PyTorch autograd version, which the
torch backend keeps and the tests compare this with); used by the cpp backend, where the
projection and its autograd graph had become about a fifth of a mapping iteration once binning
and blending were fused. Gradients flow to the means, log-scales, quaternions, opacity logits,
colours and the world_to_camera, as through the PyTorch version.
"""

from __future__ import annotations

import math

import torch

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.project import Projected, check_world_to_camera, fov_limits
from endomd_batch.splat.settings import RenderSettings


def projection_constants(camera: Camera, settings: RenderSettings) -> list[float]:
    """The kernel's 15 constants (csrc/project_cpu.h): camera, culling and footprint."""
    return [float(v) for v in (
        camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
        settings.near_mm, settings.far_mm, settings.lowpass_px2, math.log(settings.alpha_min),
        settings.cutoff_sigma ** 2, *fov_limits(camera))]


class _FusedProject(torch.autograd.Function):
    """(means, log-scales, quats | empty, logits, colours, w2c) -> the visible Gaussians' index,
    means2d, conics, depths, log-opacities, colours, cut level and half extents."""

    @staticmethod
    def forward(ctx, means, log_scales, quats, logits, colors, w2c, ext, consts):
        inputs = tuple(t.detach() for t in (means, log_scales, quats, logits, colors, w2c))
        out = ext.project_forward(*inputs, consts)
        index, level, extent = out[0], out[6], out[7]
        ctx.mark_non_differentiable(index, level, extent)
        ctx.save_for_backward(*inputs, index)
        ctx.ext, ctx.consts, ctx.aniso = ext, consts, quats.numel() > 0
        return tuple(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, _gi, g_m2, g_con, g_z, g_logo, g_col, _gl, _ge):
        *inputs, index = ctx.saved_tensors
        gm, gls, gq, glg, gcol, gw = ctx.ext.project_backward(
            *inputs, ctx.consts, index, g_m2, g_con, g_z, g_logo, g_col)
        return gm, gls, gq if ctx.aniso else None, glg, gcol, gw, None, None


def project_fused(gaussians, camera: Camera, world_to_camera: torch.Tensor,
                  settings: RenderSettings, ext) -> Projected:
    """`project.project` with the fused kernel `ext` (CPU tensors of one floating dtype)."""
    check_world_to_camera(world_to_camera)
    means = gaussians.means
    w2c = world_to_camera.to(device=means.device, dtype=means.dtype)
    quats = gaussians.quats if gaussians.quats is not None else means.new_zeros(0)
    index, means2d, conics, depths, logo, colors, level, extent = _FusedProject.apply(
        means, gaussians.log_scales, quats, gaussians.logit_opacities, gaussians.colors, w2c,
        ext, projection_constants(camera, settings))
    return Projected(index=index, means2d=means2d, conics=conics, depths=depths,
                     log_opacities=logo, colors=colors, level=level, extent_px=extent,
                     n_total=means.shape[0])
