"""Helpers for tests and benchmarks: random colon-like Gaussian scenes and a per-pixel reference.

`composite_reference` is a literal per-pixel loop with the CUDA renderers' rules (skip alpha <
alpha_min, clamp, stop before T < transmittance_min), slow, for checking the tiled rasterizer.
"""

from __future__ import annotations

import math

import torch

from endomd_batch.geometry.pinhole import backproject
from endomd_batch.splat.camera import Camera
from endomd_batch.splat.field import Gaussians
from endomd_batch.splat.project import Projected


def colon_camera(width: int, height: int) -> Camera:
    """A wide pinhole like the undistorted C3VD scope (horizontal field of view about 80 deg)."""
    f = 0.6 * width
    return Camera(width, height, f, f, 0.5 * (width - 1), 0.5 * (height - 1))


def random_gaussians(n: int, camera: Camera, *, generator: torch.Generator | None = None,
                     isotropic: bool = True, depth_mm: tuple[float, float] = (10.0, 80.0),
                     scale_mm: tuple[float, float] = (0.2, 1.0),
                     logit_opacity: tuple[float, float] = (-1.0, 2.5),
                     dtype: torch.dtype = torch.float32,
                     device: torch.device | str = "cpu") -> Gaussians:
    """Gaussians in the camera frame (identity pose) filling the view, sizes of a colon map."""
    g = generator if generator is not None else torch.Generator().manual_seed(0)

    def uni(lo, hi, *shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64) * (hi - lo) + lo

    z = uni(*depth_mm, n)
    u = uni(-0.05 * camera.width, 1.05 * camera.width, n)
    v = uni(-0.05 * camera.height, 1.05 * camera.height, n)
    means = backproject(u, v, z, camera.fx, camera.fy, camera.cx, camera.cy)
    log_s = uni(math.log(scale_mm[0]), math.log(scale_mm[1]), n, 1 if isotropic else 3)
    quats = None if isotropic else torch.randn(n, 4, generator=g, dtype=torch.float64)
    out = Gaussians(means=means, log_scales=log_s,
                    logit_opacities=uni(*logit_opacity, n),
                    colors=torch.rand(n, 3, generator=g, dtype=torch.float64), quats=quats)
    for name in ("means", "log_scales", "logit_opacities", "colors", "quats"):
        t = getattr(out, name)
        if t is not None:
            setattr(out, name, t.to(device=device, dtype=dtype))
    return out


def composite_reference(proj: Projected, camera: Camera, alpha_min: float, alpha_max: float,
                        transmittance_min: float, cutoff_sigma: float) -> torch.Tensor:
    """(H, W, 5) float64 [rgb, depth_sum, alpha] by a per-pixel front-to-back loop."""
    order = torch.sort(proj.depths.detach(), stable=True).indices
    m = proj.means2d.detach().double()[order]
    con = proj.conics.detach().double()[order]
    opa = proj.log_opacities.detach().double()[order].exp()
    col = proj.colors.detach().double()[order].tolist()
    z = proj.depths.detach().double()[order].tolist()
    out = torch.zeros(camera.height, camera.width, 5, dtype=torch.float64)
    for v in range(camera.height):
        for u in range(camera.width):
            dx, dy = u - m[:, 0], v - m[:, 1]
            d2 = con[:, 0] * dx * dx + 2 * con[:, 1] * dx * dy + con[:, 2] * dy * dy
            a_raw = (opa * torch.exp(-0.5 * d2)).tolist()
            d2 = d2.tolist()
            T, acc = 1.0, [0.0] * 5
            for k in range(len(a_raw)):
                if a_raw[k] < alpha_min or d2[k] > cutoff_sigma ** 2:
                    continue
                a = min(alpha_max, a_raw[k])
                t_next = T * (1.0 - a)
                if t_next < transmittance_min:
                    break
                w = a * T
                for c in range(3):
                    acc[c] += w * col[k][c]
                acc[3] += w * z[k]
                acc[4] += w
                T = t_next
            out[v, u] = torch.tensor(acc, dtype=torch.float64)
    return out
