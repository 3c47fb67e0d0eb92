"""The rendering API: one or two Gaussian fields -> rgb, expected depth, silhouette.

Two fields (static, transient) are rendered separately and composited as the paper's Eq. 6:
    I = I^t + (1 - alpha^t) * I^s,
with the static field's depth and alpha reported separately for the mapping loss (Eq. 7–8).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from endomd_batch.errors import ConfigError, InputError
from endomd_batch.splat.camera import Camera
from endomd_batch.splat.field import Gaussians
from endomd_batch.splat.project import check_world_to_camera, project
from endomd_batch.splat.settings import RenderSettings

# Stored normals are unit vectors or zero (unknown): any norm above one half is a known normal.
KNOWN_NORMAL_MIN_NORM = 0.5


@dataclass
class FieldRender:
    """One field's render (premultiplied: rgb = sum w c, no background)."""

    rgb: torch.Tensor  # (H, W, 3)
    depth: torch.Tensor  # (H, W) expected z = depth_sum / alpha (0 where alpha <= depth_alpha_min), mm
    depth_sum: torch.Tensor  # (H, W) sum w z, mm
    alpha: torch.Tensor  # (H, W) silhouette = sum w
    visible: torch.Tensor  # (N,) bool, no grad: Gaussians that reached the image


@dataclass
class RenderResult:
    """What the mapper's loss needs: composite rgb, static depth and alpha, transient alpha."""

    rgb: torch.Tensor  # (H, W, 3): Eq. 6 composite (or the single field over the background)
    depth: torch.Tensor  # (H, W) static field's expected z, mm
    alpha: torch.Tensor  # (H, W) static silhouette alpha^s
    static_rgb: torch.Tensor  # (H, W, 3) I^s: the static field over the background
    static: FieldRender
    transient: FieldRender | None = None  # alpha^t is transient.alpha


def composite(static_rgb, transient_rgb, transient_alpha):
    """Eq. 6, the one definition: Î = Î^t + (1 − α^t) ⊙ Î^s.

    (H, W, 3) colours and an (H, W) alpha, torch tensors or numpy arrays alike (only arithmetic
    and a trailing axis), so rendering, transient-only fitting and the evaluation's rebuild from
    the exported renders evaluate the same operations in the same order."""
    return transient_rgb + (1.0 - transient_alpha)[..., None] * static_rgb


def _require(available: bool, message: str) -> None:
    if not available:
        raise ConfigError(message)


def _cpp_available() -> bool:
    from endomd_batch.splat.raster_cpp import kernel_available

    return kernel_available()


def _gsplat_available() -> bool:
    from endomd_batch.splat.raster_gsplat import gsplat_available

    return gsplat_available()


def resolve_backend(settings: RenderSettings, device: torch.device) -> str:
    """'torch', 'cpp' or 'gsplat' for this device (`auto`: the fused kernel on the CPU when it
    builds/loads, gsplat on CUDA when installed, else torch)."""
    if settings.backend == "torch":
        return "torch"
    if settings.backend == "cpp":
        _require(device.type == "cpu",
                 f"render.backend 'cpp' (the fused CPU kernel) needs the CPU, got {device}")
        _require(_cpp_available(), "render.backend 'cpp': the fused CPU kernel could not be built "
                 "or loaded (run scripts/setup.sh; 'auto' falls back to 'torch')")
        return "cpp"
    if settings.backend == "gsplat":
        _require(device.type == "cuda", f"render.backend 'gsplat' needs a CUDA device, got {device}")
        _require(_gsplat_available(), "render.backend 'gsplat' needs the optional gsplat package "
                 "(pip install 'endomd-batch[gpu]')")
        return "gsplat"
    if device.type == "cuda" and _gsplat_available():
        return "gsplat"
    if device.type == "cpu" and _cpp_available():
        return "cpp"
    return "torch"


def render_field(gaussians, camera: Camera, world_to_camera: torch.Tensor,
                 settings: RenderSettings | None = None) -> FieldRender:
    """Render one field (a GaussianField or a Gaussians snapshot); no background."""
    settings = settings if settings is not None else RenderSettings()
    means = gaussians.means
    if means.ndim != 2 or means.shape[1] != 3:
        raise InputError(f"means must have shape (N, 3), got {tuple(means.shape)}")
    check_world_to_camera(world_to_camera)
    backend = resolve_backend(settings, means.device)
    if backend == "gsplat":
        from endomd_batch.splat.raster_gsplat import render_gsplat

        rgb, depth_sum, alpha, visible = render_gsplat(gaussians, camera, world_to_camera, settings)
    else:
        if backend == "cpp":
            from endomd_batch.splat.project_cpp import project_fused
            from endomd_batch.splat.raster_cpp import load_kernel, rasterize_cpp

            ext = load_kernel()
            proj = project_fused(gaussians, camera, world_to_camera, settings, ext)
            rgb, depth_sum, alpha = rasterize_cpp(proj, camera, settings, ext)
        else:
            from endomd_batch.splat.raster_torch import rasterize_torch

            proj = project(gaussians, camera, world_to_camera, settings)
            rgb, depth_sum, alpha = rasterize_torch(proj, camera, settings)
        visible = proj.visible_mask()
    thr = settings.depth_alpha_min
    depth = torch.where(alpha > thr, depth_sum / alpha.clamp_min(thr), torch.zeros_like(alpha))
    return FieldRender(rgb=rgb, depth=depth, depth_sum=depth_sum, alpha=alpha, visible=visible)


def light_scale(dist_mm: torch.Tensor, settings: RenderSettings) -> torch.Tensor:
    """(light_reference / d)^exponent: the camera-attached light's falloff at distance d."""
    d = dist_mm.clamp_min(settings.near_mm)
    return (settings.light_reference_mm / d) ** settings.light_falloff_exponent


def depth_normals(depth_z: torch.Tensor, camera: Camera, step_px: int = 2,
                  min_cos: float = 0.0) -> torch.Tensor:
    """(H, W, 3) unit surface normals, camera frame, of a z-depth map (mm, 0 = none), edge-aware;
    zero where no normal can be told.

    Along each image axis the tangent is the one-sided difference `step_px` away (wider than one
    pixel, so small depth bumps do not read as tilts) toward the side whose depth changes least:
    at an occlusion edge that is the side on the same surface, so a fold's silhouette does not
    tilt the wall beside it. Zero where the pixel or both neighbours along an axis have no depth,
    and where even the flatter side gives |cos θ| < `min_cos` against the viewing ray: a surface
    that steep is an occlusion edge, not a wall whose shading can be trusted.

    Not `geometry.icp.normals_from_points` (central differences, float64 numpy, no normal
    unless all four neighbours have depth): shading wants a normal up to a fold's silhouette,
    ICP wants none there. Sharing one estimator would change the ICP's or the shading's numbers.
    """
    z = depth_z.detach()
    h, w = z.shape
    s = int(step_px)
    p = camera.pixel_rays(z.device, z.dtype) * z.unsqueeze(-1)
    pp = torch.nn.functional.pad(p.permute(2, 0, 1).unsqueeze(0), (s, s, s, s))[0].permute(1, 2, 0)

    def tangent(fwd: torch.Tensor, bwd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The one-sided difference toward the flatter known neighbour, and whether there is one."""
        f_ok, b_ok = fwd[..., 2] > 0, bwd[..., 2] > 0
        df, db = fwd - p, p - bwd
        use_f = f_ok & (~b_ok | (df[..., 2].abs() <= db[..., 2].abs()))
        return torch.where(use_f.unsqueeze(-1), df, db), f_ok | b_ok

    tu, ok_u = tangent(pp[s:s + h, 2 * s:], pp[s:s + h, :w])
    tv, ok_v = tangent(pp[2 * s:, s:s + w], pp[:h, s:s + w])
    n = torch.linalg.cross(tu, tv, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    dot = (n * p).sum(-1)
    n = torch.where((dot > 0).unsqueeze(-1), -n, n)  # facing the camera
    cos = dot.abs() / p.norm(dim=-1).clamp_min(1e-12)
    ok = (z > 0) & ok_u & ok_v & (cos >= min_cos) & (cos > 0)
    return torch.where(ok.unsqueeze(-1), n, torch.zeros_like(n))


def lambert(normals: torch.Tensor, points: torch.Tensor, settings: RenderSettings) -> torch.Tensor:
    """(...,) factor max(cos θ, light_cosine_min)^light_cosine_exponent of a light at the origin
    (the camera) on surfaces with unit `normals` at `points` (both camera frame, (..., 3)); 1
    where the normal is unknown (zero). No gradient."""
    n = normals.detach()
    known = n.norm(dim=-1) > KNOWN_NORMAL_MIN_NORM
    cos = (n * points.detach()).sum(-1).abs() / points.detach().norm(dim=-1).clamp_min(1e-12)
    f = cos.clamp(settings.light_cosine_min, 1.0) ** settings.light_cosine_exponent
    return torch.where(known, f, torch.ones_like(f))


def light_factor(points_cam: torch.Tensor, normals_cam: torch.Tensor | None,
                 settings: RenderSettings) -> torch.Tensor:
    """(...,) what the camera's light multiplies a stored static colour by at camera-frame
    `points_cam` (..., 3): the falloff with distance and, given normals, Lambert's cosine. The
    one definition of the light model: `lit` applies it, densification divides it out."""
    f = light_scale(points_cam.norm(dim=-1), settings)
    if normals_cam is not None and settings.light_cosine_exponent != 0.0:
        f = f * lambert(normals_cam, points_cam, settings)
    return f


def lit(gaussians, world_to_camera: torch.Tensor, settings: RenderSettings):
    """The static field as the camera's light shows it from this pose: colours times the falloff
    with distance (RenderSettings.light_falloff_exponent) and, for Gaussians with normals,
    Lambert's cosine (light_cosine_exponent); unchanged when both are off."""
    normals = getattr(gaussians, "normals", None)
    shade = settings.light_cosine_exponent != 0.0 and normals is not None
    if settings.light_falloff_exponent == 0.0 and not shade:
        return gaussians
    w2c = world_to_camera.to(gaussians.means)
    rel = gaussians.means @ w2c[:3, :3].T + w2c[:3, 3]
    scale = light_factor(rel, normals @ w2c[:3, :3].T if shade else None, settings)
    colors = gaussians.colors * scale.unsqueeze(1)
    return Gaussians(gaussians.means, gaussians.log_scales, gaussians.logit_opacities, colors,
                     gaussians.quats)


def render(fields, camera: Camera, world_to_camera: torch.Tensor | Sequence[torch.Tensor],
           settings: RenderSettings | None = None) -> RenderResult:
    """Render a static field, or (static, transient) composited per Eq. 6.

    `fields`: one field, or a sequence of one or two (static first). `world_to_camera`: a 4x4
    tensor shared by the fields, or one per field (e.g. a camera-attached transient field with the
    identity). The background colour of the settings goes behind the static field only.
    """
    settings = settings if settings is not None else RenderSettings()
    if isinstance(fields, Sequence) and not hasattr(fields, "means"):
        fields = list(fields)
    else:
        fields = [fields]
    if not 1 <= len(fields) <= 2:
        raise InputError(f"render takes one or two fields (static, transient), got {len(fields)}")
    if torch.is_tensor(world_to_camera):
        poses = [world_to_camera] * len(fields)
    else:
        poses = list(world_to_camera)
        if len(poses) != len(fields):
            raise InputError(f"got {len(poses)} poses for {len(fields)} fields")

    static = render_field(lit(fields[0], poses[0], settings), camera, poses[0], settings)
    rgb_s = static.rgb
    if any(settings.background_rgb):
        bg = torch.tensor(settings.background_rgb, dtype=rgb_s.dtype, device=rgb_s.device)
        rgb_s = rgb_s + (1.0 - static.alpha).unsqueeze(-1) * bg
    if len(fields) == 1:
        return RenderResult(rgb=rgb_s, depth=static.depth, alpha=static.alpha, static_rgb=rgb_s,
                            static=static)
    transient = render_field(fields[1], camera, poses[1], settings)
    rgb = composite(rgb_s, transient.rgb, transient.alpha)
    return RenderResult(rgb=rgb, depth=static.depth, alpha=static.alpha, static_rgb=rgb_s,
                        static=static, transient=transient)
