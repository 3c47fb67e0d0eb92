"""Densification from an RGB-D frame and pruning, as operations on a GaussianField.

Densify (SplaTAM/EndoGSLAM style): back-project the valid-depth pixels where the current render
does not explain the frame — static silhouette below `silhouette_max`, or rendered depth behind
the observed depth by more than `depth_error_median_factor` x the median depth error — each into
one Gaussian with scale = factor x stride x depth / focal. Prune: the mask of the Gaussians with
low opacity, too large, or non-finite (the caller removes them: field.remove_gaussians).
"""

from __future__ import annotations

import math

import torch

from endomd_batch.errors import InputError
from endomd_batch.geometry.pinhole import backproject
from endomd_batch.splat.camera import Camera
from endomd_batch.splat.field import GaussianField, add_gaussians
from endomd_batch.splat.project import check_world_to_camera
from endomd_batch.splat.settings import DensifySettings, PruneSettings


def _check_frame(rgb: torch.Tensor, depth_mm: torch.Tensor, camera: Camera) -> None:
    hw = (camera.height, camera.width)
    if tuple(depth_mm.shape) != hw:
        raise InputError(f"depth has shape {tuple(depth_mm.shape)}, camera is {hw}")
    if tuple(rgb.shape) != (*hw, 3):
        raise InputError(f"rgb has shape {tuple(rgb.shape)}, expected {(*hw, 3)}")


def densify_mask(depth_mm: torch.Tensor, settings: DensifySettings,
                 rendered_alpha: torch.Tensor | None = None,
                 rendered_depth: torch.Tensor | None = None) -> torch.Tensor:
    """(H, W) bool: pixels that get a new Gaussian (all valid pixels when nothing is rendered)."""
    depth = depth_mm.detach()
    valid = torch.isfinite(depth) & (depth > settings.min_depth_mm) & (depth < settings.max_depth_mm)
    s = settings.pixel_stride_px
    if s > 1:
        grid = torch.zeros_like(valid)
        grid[::s, ::s] = True
        valid &= grid
    if rendered_alpha is None:
        return valid
    if rendered_depth is None:
        raise InputError("densify_mask needs the rendered depth together with the rendered alpha")
    alpha = rendered_alpha.detach()
    rdepth = rendered_depth.detach()
    if alpha.shape != depth.shape or rdepth.shape != depth.shape:
        raise InputError(f"rendered alpha/depth {tuple(alpha.shape)}/{tuple(rdepth.shape)} do not "
                         f"match the frame {tuple(depth.shape)}")
    empty = alpha < settings.silhouette_max
    covered = valid & ~empty
    err = torch.where(valid, rdepth - depth, torch.zeros_like(depth))
    if bool(covered.any()):
        median = err[covered].abs().median()
        thr = torch.clamp(settings.depth_error_median_factor * median, min=settings.depth_error_min_mm)
        behind = err > thr
    else:
        behind = torch.zeros_like(valid)
    return valid & (empty | behind)


def pixel_gaussians(v: torch.Tensor, u: torch.Tensor, rgb: torch.Tensor, depth_mm: torch.Tensor,
                    camera: Camera, world_to_camera: torch.Tensor, scale_mm: torch.Tensor,
                    opacity: float, *, isotropic: bool = True,
                    normals_cam: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Gaussian parameters (world frame) at pixels (v, u), back-projected at their depth,
    T^{-1}(D(u) K^{-1} ū), with the pixels' colours, one-sigma sizes `scale_mm` (n,) and one
    opacity. Shared by the static densification and the transient sets (Eq. 9). `normals_cam`:
    (H, W, 3) camera-frame normals of the frame (render.depth_normals), stored rotated to the
    world frame when given."""
    dt = depth_mm.dtype if depth_mm.is_floating_point() else torch.float32
    n = v.numel()
    z = depth_mm.detach()[v, u].to(dt)
    p_cam = backproject(u.to(dt), v.to(dt), z, camera.fx, camera.fy, camera.cx, camera.cy)
    w2c = world_to_camera.detach().to(device=z.device, dtype=dt)
    R, t = w2c[:3, :3], w2c[:3, 3]
    log_s = scale_mm.to(dt).log().unsqueeze(1)
    params = {
        "means": (p_cam - t) @ R,  # R^T (p - t), row vectors
        "log_scales": log_s if isotropic else log_s.expand(n, 3).contiguous(),
        "logit_opacities": torch.full((n,), math.log(opacity / (1.0 - opacity)),
                                      device=z.device, dtype=dt),
        "colors": rgb.detach()[v, u].to(dt),
    }
    if not isotropic:
        q = torch.zeros(n, 4, device=z.device, dtype=dt)
        q[:, 0] = 1.0
        params["quats"] = q
    if normals_cam is not None:
        params["normals"] = normals_cam.detach()[v, u].to(dt) @ R  # world: Rᵀ n
    return params


def gaussians_from_pixels(mask: torch.Tensor, rgb: torch.Tensor, depth_mm: torch.Tensor,
                          camera: Camera, world_to_camera: torch.Tensor,
                          settings: DensifySettings, *, isotropic: bool = True,
                          normals_cam: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """New Gaussian parameters (world frame) back-projected from the pixels in `mask`."""
    _check_frame(rgb, depth_mm, camera)
    check_world_to_camera(world_to_camera)
    v, u = mask.nonzero(as_tuple=True)  # row-major: deterministic
    n = v.numel()
    if n > settings.max_new_gaussians:
        pick = torch.linspace(0, n - 1, settings.max_new_gaussians, device=v.device).round().long()
        v, u = v[pick], u[pick]
    z = depth_mm.detach()[v, u]
    scale = settings.scale_factor * settings.pixel_stride_px * z / camera.focal_mean
    return pixel_gaussians(v, u, rgb, depth_mm, camera, world_to_camera, scale,
                           settings.initial_opacity, isotropic=isotropic, normals_cam=normals_cam)


def densify_from_frame(field: GaussianField, rgb: torch.Tensor, depth_mm: torch.Tensor,
                       camera: Camera, world_to_camera: torch.Tensor, settings: DensifySettings,
                       render=None, normals_cam: torch.Tensor | None = None) -> int:
    """Add Gaussians where `render` (a RenderResult/FieldRender of the static field, or None for an
    empty map) does not explain the frame; returns how many were added. A field that stores
    normals takes them from `normals_cam` ((H, W, 3), camera frame; zero = unknown)."""
    _check_frame(rgb, depth_mm, camera)
    alpha = None if render is None else render.alpha
    rdepth = None if render is None else render.depth
    mask = densify_mask(depth_mm, settings, alpha, rdepth)
    if field.normals is not None and normals_cam is None:
        normals_cam = torch.zeros((*depth_mm.shape, 3), device=field.device)
    elif field.normals is None:
        normals_cam = None
    new = gaussians_from_pixels(mask, rgb.to(field.device), depth_mm.to(field.device), camera,
                                world_to_camera, settings, isotropic=field.isotropic,
                                normals_cam=None if normals_cam is None
                                else normals_cam.to(field.device))
    new = {k: v.to(dtype=field.dtype) for k, v in new.items()}
    add_gaussians(field, new)
    return new["means"].shape[0]


def prune_mask(field: GaussianField, settings: PruneSettings) -> torch.Tensor:
    """(N,) bool: Gaussians to remove — opacity below min, largest scale above max, non-finite."""
    with torch.no_grad():
        finite = torch.ones(len(field), dtype=torch.bool, device=field.device)
        for p in field.params.values():
            finite &= torch.isfinite(p).reshape(len(field), -1).all(dim=1)
        low = field.opacities() < settings.min_opacity
        big = field.log_scales.max(dim=1).values > math.log(settings.max_scale_mm)
        return ~finite | low | big
