"""EWA projection of 3D Gaussians to image-plane Gaussians (Zwicker et al. 2002; 3DGS sec. 4).

Differentiable (autograd) with respect to means, log-scales, quaternions, opacity logits, colours
and the 4x4 world_to_camera. Culling happens before any division by depth, so culled Gaussians
never put NaN into a gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from endomd_batch.errors import InputError
from endomd_batch.geometry.pinhole import project_inverse_depth
from endomd_batch.splat.camera import Camera
from endomd_batch.splat.settings import RenderSettings


@dataclass
class Projected:
    """Image-plane Gaussians of the visible subset of a field (M of its N Gaussians)."""

    index: torch.Tensor  # (M,) long: which Gaussians of the field these are
    means2d: torch.Tensor  # (M, 2) px, pixel (u, v) centred at (u, v)
    conics: torch.Tensor  # (M, 3) inverse 2D covariance (a, b, c): [[a, b], [b, c]], px^-2
    depths: torch.Tensor  # (M,) camera z, mm
    log_opacities: torch.Tensor  # (M,) log(sigmoid(logit))
    colors: torch.Tensor  # (M, 3)
    level: torch.Tensor  # (M,) no grad: squared Mahalanobis radius where the Gaussian is cut
    extent_px: torch.Tensor  # (M, 2) no grad: half-width/height of the cut ellipse, px
    n_total: int  # N

    def visible_mask(self) -> torch.Tensor:
        mask = torch.zeros(self.n_total, dtype=torch.bool, device=self.index.device)
        mask[self.index] = True
        return mask


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) w-first quaternions (any norm) -> (N, 3, 3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def check_world_to_camera(world_to_camera: torch.Tensor) -> None:
    if not torch.is_tensor(world_to_camera) or tuple(world_to_camera.shape) != (4, 4):
        shape = tuple(world_to_camera.shape) if torch.is_tensor(world_to_camera) else type(world_to_camera)
        raise InputError(f"world_to_camera must be a 4x4 tensor, got {shape}")
    if not bool(torch.isfinite(world_to_camera.detach()).all()):
        raise InputError("world_to_camera has non-finite entries")


def project(gaussians, camera: Camera, world_to_camera: torch.Tensor,
            settings: RenderSettings) -> Projected:
    """Project the Gaussians that can contribute to the image.

    `gaussians` has tensors `means` (N,3), `log_scales` (N,1|3), `quats` (N,4) or None (isotropic),
    `logit_opacities` (N,), `colors` (N,3). A Gaussian is kept when near < z < far, its opacity
    reaches alpha_min, and its cut ellipse (min(cutoff_sigma^2, 2 ln(opacity/alpha_min)) in
    Mahalanobis distance) covers a pixel centre's row and column range inside the image.
    """
    check_world_to_camera(world_to_camera)
    means = gaussians.means
    w2c = world_to_camera.to(device=means.device, dtype=means.dtype)
    R, t = w2c[:3, :3], w2c[:3, 3]
    log_amin = math.log(settings.alpha_min)
    idx = _in_frustum(means, gaussians.logit_opacities, R, t, settings, log_amin)

    means2d, J, z = _perspective(means[idx] @ R.T + t, camera)
    quats = None if gaussians.quats is None else gaussians.quats[idx]
    cxx, cxy, cyy = _covariance2d(J, R, gaussians.log_scales[idx], quats)
    cxx = cxx + settings.lowpass_px2
    cyy = cyy + settings.lowpass_px2
    det = cxx * cyy - cxy * cxy
    inv_det = 1.0 / det
    conics = torch.stack([cyy * inv_det, -cxy * inv_det, cxx * inv_det], dim=-1)
    logo = torch.nn.functional.logsigmoid(gaussians.logit_opacities[idx])
    level, extent, sel = _footprint(means2d, cxx, cyy, det, logo, camera, settings, log_amin)
    all_ok = sel.numel() == idx.numel()

    def pick(v):
        return v if all_ok else v[sel]

    return Projected(
        index=pick(idx),
        means2d=pick(means2d),
        conics=pick(conics),
        depths=pick(z),
        log_opacities=pick(logo),
        colors=pick(gaussians.colors[idx]),
        level=pick(level),
        extent_px=pick(extent),
        n_total=means.shape[0],
    )


@torch.no_grad()
def _in_frustum(means: torch.Tensor, logit_opacities: torch.Tensor, R: torch.Tensor,
                t: torch.Tensor, settings: RenderSettings, log_amin: float) -> torch.Tensor:
    """(M,) indices of the Gaussians between the near and far planes that are opaque enough to
    reach alpha_min anywhere; chosen before any division by depth (no NaN in a gradient)."""
    z_all = means @ R[2] + t[2]  # no_grad: nothing here joins the graph
    logo_all = torch.nn.functional.logsigmoid(logit_opacities)
    keep = (z_all > settings.near_mm) & (z_all < settings.far_mm) & (logo_all >= log_amin)
    return keep.nonzero().squeeze(1)


def fov_limits(camera: Camera) -> tuple[float, float, float, float]:
    """(-min, max) of x/z, then of y/z, in the perspective map's Jacobian: 1.3x the field of view,
    so that Gaussians far outside the image do not get huge footprints (as 3DGS and gsplat)."""
    tan_x, tan_y = 0.5 * camera.width / camera.fx, 0.5 * camera.height / camera.fy
    return (camera.cx / camera.fx + 0.3 * tan_x, (camera.width - camera.cx) / camera.fx + 0.3 * tan_x,
            camera.cy / camera.fy + 0.3 * tan_y, (camera.height - camera.cy) / camera.fy + 0.3 * tan_y)


def _perspective(p: torch.Tensor, camera: Camera
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel centres (M, 2) of camera-frame means `p`, the (M, 2, 3) Jacobian of the
    perspective map there, and the depths z (M,)."""
    x, y, z = p.unbind(-1)
    fx, fy = camera.fx, camera.fy
    lim_xn, lim_xp, lim_yn, lim_yp = fov_limits(camera)
    inv_z = 1.0 / z
    tx = (x * inv_z).clamp(-lim_xn, lim_xp)
    ty = (y * inv_z).clamp(-lim_yn, lim_yp)
    means2d = torch.stack(project_inverse_depth(x, y, inv_z, fx, fy, camera.cx, camera.cy), dim=-1)

    # J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]  (tx, ty already divided by z)
    zeros = torch.zeros_like(z)
    J = torch.stack(
        [fx * inv_z, zeros, -fx * tx * inv_z, zeros, fy * inv_z, -fy * ty * inv_z], dim=-1
    ).reshape(-1, 2, 3)
    return means2d, J, z


def _covariance2d(J: torch.Tensor, R: torch.Tensor, log_s: torch.Tensor,
                  quats: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(cxx, cxy, cyy) of the image-plane covariance J R Σ Rᵀ Jᵀ (before the low-pass)."""
    if quats is None:
        if log_s.shape[-1] != 1:
            raise InputError("Gaussians without quaternions must have isotropic (N, 1) log-scales")
        # R S S^T R^T = s^2 I in any frame: cov2d = s^2 J J^T
        s2 = (2.0 * log_s[:, 0]).exp()
        j0, j2, j4, j5 = J[:, 0, 0], J[:, 0, 2], J[:, 1, 1], J[:, 1, 2]
        return s2 * (j0 * j0 + j2 * j2), s2 * (j2 * j5), s2 * (j4 * j4 + j5 * j5)
    scales = log_s.exp().expand(-1, 3)
    M = (J @ R) @ quat_to_rotmat(quats)
    Ms = M * scales.unsqueeze(1)
    cov = Ms @ Ms.transpose(1, 2)
    return cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]


@torch.no_grad()
def _footprint(means2d: torch.Tensor, cxx: torch.Tensor, cyy: torch.Tensor, det: torch.Tensor,
               logo: torch.Tensor, camera: Camera, settings: RenderSettings, log_amin: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cut level (squared Mahalanobis radius), the cut ellipse's half extents (M, 2) px, and
    the indices (into the M) of the Gaussians whose ellipse reaches a pixel centre."""
    level = torch.clamp(2.0 * (logo - log_amin), max=settings.cutoff_sigma ** 2)
    hx = (level * cxx).sqrt()
    hy = (level * cyy).sqrt()
    mx, my = means2d.unbind(-1)
    ok = ((det > 0) & (level > 0)
          & (mx + hx >= 0) & (mx - hx <= camera.width - 1)
          & (my + hy >= 0) & (my - hy <= camera.height - 1)
          & torch.isfinite(mx) & torch.isfinite(my) & torch.isfinite(hx) & torch.isfinite(hy))
    return level, torch.stack([hx, hy], dim=-1), ok.nonzero().squeeze(1)
