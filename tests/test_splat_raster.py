"""Pure-PyTorch rasterizer: semantics against a per-pixel loop, analytic cases, gradients."""

import math

import pytest
import torch

from endomd_batch.splat import Camera, Gaussians, render
from endomd_batch.splat import RenderSettings as _RenderSettings
from endomd_batch.splat.project import project
from endomd_batch.splat.raster_torch import bin_tiles, rasterize_torch
from endomd_batch.splat.testing import colon_camera, composite_reference, random_gaussians

F64 = torch.float64
EYE = torch.eye(4, dtype=F64)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def RenderSettings(**kw):
    """This file tests the PyTorch reference (the fused kernel: test_splat_raster_cpp.py)."""
    return _RenderSettings(**{"backend": "torch", **kw})



def _gaussians(means, log_scale, logit, colors, dtype=F64):
    n = len(means)
    return Gaussians(
        means=torch.tensor(means, dtype=dtype),
        log_scales=torch.full((n, 1), float(log_scale), dtype=dtype),
        logit_opacities=torch.full((n,), float(logit), dtype=dtype),
        colors=torch.tensor(colors, dtype=dtype),
    )


@pytest.mark.parametrize("isotropic", [True, False])
def test_tiled_rasterizer_matches_per_pixel_loop(isotropic):
    cam = colon_camera(37, 29)
    g = random_gaussians(120, cam, isotropic=isotropic, dtype=F64, scale_mm=(1.0, 6.0),
                         generator=torch.Generator().manual_seed(3), logit_opacity=(0.0, 8.0))
    s = RenderSettings(chunk_gaussians=5)
    proj = project(g, cam, EYE, s)
    rgb, dsum, alpha = rasterize_torch(proj, cam, s)
    ref = composite_reference(proj, cam, s.alpha_min, s.alpha_max, s.transmittance_min,
                              s.cutoff_sigma)
    assert alpha.max() > 0.999  # some pixels reach early termination
    torch.testing.assert_close(rgb, ref[..., :3], atol=1e-12, rtol=0)
    torch.testing.assert_close(dsum, ref[..., 3], atol=1e-10, rtol=0)
    torch.testing.assert_close(alpha, ref[..., 4], atol=1e-12, rtol=0)


def test_image_does_not_depend_on_tiles_or_chunks():
    cam = colon_camera(45, 33)
    g = random_gaussians(150, cam, dtype=F64, generator=torch.Generator().manual_seed(4))
    base = render(g, cam, EYE, RenderSettings())
    for kw in ({"tile_size_px": 4}, {"tile_size_px": 16}, {"tile_size_px": 5},
               {"chunk_gaussians": 1}, {"chunk_elements": 1024, "chunk_gaussians": 3}):
        other = render(g, cam, EYE, RenderSettings(**kw))
        torch.testing.assert_close(other.rgb, base.rgb, atol=1e-12, rtol=0)
        torch.testing.assert_close(other.depth, base.depth, atol=1e-9, rtol=0)


def test_exact_tile_cull_keeps_every_contributing_pair():
    cam = colon_camera(64, 48)
    g = random_gaussians(300, cam, isotropic=False, dtype=F64,
                         generator=torch.Generator().manual_seed(5))
    s = RenderSettings(tile_size_px=8)
    proj = project(g, cam, EYE, s)
    layout = bin_tiles(proj, cam, s)
    # every Gaussian whose cut ellipse covers a pixel centre of a tile is listed for it
    yy, xx = torch.meshgrid(torch.arange(cam.height, dtype=F64), torch.arange(cam.width, dtype=F64),
                            indexing="ij")
    m = proj.means2d.detach()
    a, b, c = proj.conics.detach().unbind(-1)
    dx = xx.reshape(-1, 1) - m[:, 0]
    dy = yy.reshape(-1, 1) - m[:, 1]
    d2 = a * dx * dx + 2 * b * dx * dy + c * dy * dy
    hit = d2 <= proj.level  # (pixels, gaussians)
    tile_of_px = (yy.reshape(-1).long() // 8) * layout.n_tx + (xx.reshape(-1).long() // 8)
    need = set()
    for p, gi in hit.nonzero().tolist():
        need.add((int(tile_of_px[p]), gi))
    have = set(zip(layout.pair_tile.tolist(), layout.pair_gauss.tolist(), strict=True))
    assert need <= have
    assert len(have) < 1.3 * len(need)  # and few pairs that contribute nothing


def test_single_gaussian_image_and_alpha():
    cam = Camera(21, 17, fx=20.0, fy=20.0, cx=10.0, cy=8.0)
    z, s_mm = 10.0, 1.0
    g = _gaussians([[0.0, 0.0, z]], math.log(s_mm), 0.0, [[0.2, 0.4, 0.6]])  # opacity 0.5
    s = RenderSettings(cutoff_sigma=math.inf, alpha_min=1e-9)
    r = render(g, cam, EYE, s)
    var = (20.0 * s_mm / z) ** 2 + s.lowpass_px2
    v, u = torch.meshgrid(torch.arange(17, dtype=F64), torch.arange(21, dtype=F64), indexing="ij")
    expect = 0.5 * torch.exp(-0.5 * ((u - 10.0) ** 2 + (v - 8.0) ** 2) / var)
    torch.testing.assert_close(r.alpha, expect, atol=1e-12, rtol=0)
    torch.testing.assert_close(r.rgb, expect.unsqueeze(-1) * torch.tensor([0.2, 0.4, 0.6], dtype=F64),
                               atol=1e-12, rtol=0)
    seen = r.alpha > s.depth_alpha_min
    assert 0 < int((~seen).sum()) < 60  # far corners: below the alpha where depth is defined
    torch.testing.assert_close(r.depth[seen], torch.full_like(r.depth[seen], z), atol=1e-9, rtol=0)
    assert bool((r.depth[~seen] == 0).all())


def test_default_cut_is_three_sigma_and_alpha_min():
    cam = Camera(41, 5, fx=40.0, fy=40.0, cx=20.0, cy=2.0)
    g = _gaussians([[0.0, 0.0, 10.0]], math.log(1.0), 10.0, [[1.0, 1.0, 1.0]])
    g.logit_opacities.requires_grad_()
    s = RenderSettings()
    r = render(g, cam, EYE, s)
    (grad_centre,) = torch.autograd.grad(r.alpha[2, 20], g.logit_opacities, retain_graph=True)
    (grad_side,) = torch.autograd.grad(r.alpha[2, 22], g.logit_opacities, retain_graph=True)
    assert float(grad_centre) == 0.0  # clamped: no gradient through the clamp
    assert float(grad_side) > 0.0
    r.alpha = r.alpha.detach()
    sigma = math.sqrt((40.0 / 10.0) ** 2 + s.lowpass_px2)
    du = (torch.arange(41, dtype=F64) - 20.0).abs()
    inside = (du / sigma <= 3.0)
    assert bool((r.alpha[2][~inside] == 0).all())
    assert bool((r.alpha[2][inside] >= s.alpha_min).all())
    assert float(r.alpha[2, 20]) == pytest.approx(0.99)  # clamped at alpha_max
    assert float(r.alpha[2, 22]) < 0.99


def test_plane_of_gaussians_renders_plane_depth():
    cam = Camera(32, 24, fx=30.0, fy=30.0, cx=15.5, cy=11.5)
    z = 50.0
    xs = torch.linspace(-40, 40, 41, dtype=F64)
    gx, gy = torch.meshgrid(xs, xs, indexing="ij")
    means = torch.stack([gx.reshape(-1), gy.reshape(-1), torch.full((41 * 41,), z, dtype=F64)], 1)
    n = means.shape[0]
    g = Gaussians(means, torch.full((n, 1), math.log(2.0), dtype=F64),
                  torch.full((n,), 3.0, dtype=F64), torch.full((n, 3), 0.5, dtype=F64))
    r = render(g, cam, EYE, RenderSettings())
    torch.testing.assert_close(r.depth, torch.full_like(r.depth, z), atol=1e-9, rtol=0)
    assert float(r.alpha.min()) > 0.999  # an opaque layer: alpha 1 up to early termination
    assert float(r.alpha.max()) <= 1.0


def test_front_gaussian_occludes_back_one():
    cam = Camera(9, 9, fx=10.0, fy=10.0, cx=4.0, cy=4.0)
    front = [[0.0, 0.0, 10.0]]
    back = [[0.0, 0.0, 20.0]]
    g = _gaussians(back + front, math.log(5.0), 8.0, [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    r = render(g, cam, EYE, RenderSettings())
    # the front (red) Gaussian is clamped at 0.99 at the centre; blue gets 0.99 of the rest
    centre = r.rgb[4, 4]
    assert float(centre[0]) == pytest.approx(0.99, abs=1e-12)
    assert float(centre[2]) == pytest.approx(0.01 * 0.99, abs=1e-12)
    assert float(r.depth[4, 4]) == pytest.approx((0.99 * 10 + 0.0099 * 20) / 0.9999, abs=1e-9)


def test_early_termination_stops_before_transmittance_floor():
    cam = Camera(3, 3, fx=10.0, fy=10.0, cx=1.0, cy=1.0)
    zs = [[0.0, 0.0, 10.0 + k] for k in range(6)]
    g = _gaussians(zs, math.log(20.0), 8.0, [[1.0, 1.0, 1.0]] * 6)
    r = render(g, cam, EYE, RenderSettings())
    # two layers of 0.99 leave T = 1e-4, a third would take it below: exactly two composited
    assert float(r.alpha[1, 1]) == pytest.approx(0.99 + 0.01 * 0.99, abs=1e-12)
    assert float(r.depth[1, 1]) == pytest.approx((0.99 * 10 + 0.0099 * 11) / 0.9999, abs=1e-9)


def test_culled_gaussians_behind_camera_have_zero_finite_gradients():
    cam = colon_camera(16, 12)
    g = random_gaussians(30, cam, dtype=F64, generator=torch.Generator().manual_seed(6))
    means = g.means.clone()
    means[:5, 2] = torch.tensor([0.0, -5.0, 1e-9, 0.5, -1e-3], dtype=F64)  # at/behind the camera
    means.requires_grad_()
    g2 = Gaussians(means, g.log_scales, g.logit_opacities, g.colors)
    r = render(g2, cam, EYE, RenderSettings())
    (r.rgb.sum() + r.depth.sum()).backward()
    assert torch.isfinite(means.grad).all()
    assert bool((means.grad[:5] == 0).all())
    assert float(means.grad[5:].abs().sum()) > 0


def _gradcheck_scene(isotropic, settings, logit_opacity=(-1.0, 2.0)):
    cam = Camera(13, 11, fx=12.0, fy=13.0, cx=6.2, cy=4.9)
    g = random_gaussians(14, cam, isotropic=isotropic, dtype=F64, scale_mm=(1.0, 4.0),
                         depth_mm=(15.0, 40.0), logit_opacity=logit_opacity,
                         generator=torch.Generator().manual_seed(11 + isotropic))
    pose = torch.eye(4, dtype=F64)
    pose[:3, 3] = torch.tensor([0.4, -0.3, 1.0], dtype=F64)
    weights = torch.randn(11, 13, 5, dtype=F64, generator=torch.Generator().manual_seed(1))

    def loss(means, log_scales, logits, colors, pose, *quats):
        gg = Gaussians(means, log_scales, logits, colors, quats[0] if quats else None)
        r = render(gg, cam, pose, settings)
        return ((r.rgb * weights[..., :3]).sum() + 0.05 * (r.static.depth_sum * weights[..., 3]).sum()
                + (r.alpha * weights[..., 4]).sum())

    inputs = [g.means, g.log_scales, g.logit_opacities, g.colors, pose]
    if not isotropic:
        inputs.append(g.quats)
    return loss, [t.clone().requires_grad_() for t in inputs]


@pytest.mark.parametrize("isotropic", [True, False])
def test_gradients_match_finite_differences(isotropic):
    # smooth settings: no cut, no skip threshold, no early exit -> the image is C^1
    s = RenderSettings(cutoff_sigma=math.inf, alpha_min=1e-12, transmittance_min=1e-12,
                       alpha_max=0.9999, tile_size_px=4, chunk_gaussians=3)
    loss, inputs = _gradcheck_scene(isotropic, s)
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradients_with_default_cuts_match_finite_differences():
    # the default thresholds make the image piecewise smooth; this fixed scene has no kink
    # within eps of any parameter (CPU rendering is deterministic)
    # (opacities up to 0.998: some pixels are clamped at alpha_max, with zero gradient there)
    s = RenderSettings(chunk_gaussians=4)
    loss, inputs = _gradcheck_scene(False, s, logit_opacity=(-1.0, 6.0))
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-7, atol=1e-5, rtol=1e-4)


def test_float32_matches_float64():
    cam = colon_camera(60, 48)
    g64 = random_gaussians(400, cam, dtype=F64, generator=torch.Generator().manual_seed(8))
    g32 = Gaussians(*(t.float() for t in (g64.means, g64.log_scales, g64.logit_opacities,
                                          g64.colors)))
    r64 = render(g64, cam, EYE)
    r32 = render(g32, cam, torch.eye(4))
    torch.testing.assert_close(r32.rgb.double(), r64.rgb, atol=2e-4, rtol=0)
    torch.testing.assert_close(r32.alpha.double(), r64.alpha, atol=2e-4, rtol=0)


def test_cached_and_recomputed_backward_agree_and_survive_retain_graph():
    cam = colon_camera(40, 30)
    base = random_gaussians(200, cam, dtype=F64, generator=torch.Generator().manual_seed(9))
    grads = []
    for cache in (0, 3000, 1 << 22):  # recompute all, some chunks cached, all cached
        g = Gaussians(*(t.clone().requires_grad_() for t in (base.means, base.log_scales,
                                                             base.logit_opacities, base.colors)))
        r = render(g, cam, EYE, RenderSettings(cache_elements=cache, chunk_gaussians=4))
        loss = (r.rgb ** 2).sum() + r.depth.sum() + r.alpha.sum()
        first = torch.autograd.grad(loss, [g.means, g.colors], retain_graph=True)
        second = torch.autograd.grad(loss, [g.means, g.colors])
        for a, b in zip(first, second, strict=True):
            assert torch.equal(a, b)
        grads.append(first)
    for other in grads[1:]:
        for a, b in zip(grads[0], other, strict=True):
            torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
