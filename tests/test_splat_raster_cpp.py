"""The fused C++ CPU rasterizer against the PyTorch reference: forward and gradients on random
scenes, edge cases, determinism, backend choice and the fallback when it cannot be built."""

import math
import os
import shutil
import subprocess
import sys

import pytest
import torch

from endomd_batch.splat import Camera, Gaussians, RenderSettings, render
from endomd_batch.splat.project import project
from endomd_batch.splat.raster_cpp import load_kernel, rasterize_cpp
from endomd_batch.splat.render import resolve_backend
from endomd_batch.splat.testing import colon_camera, composite_reference, random_gaussians

F64 = torch.float64

pytestmark = [
    pytest.mark.skipif(load_kernel() is None,
                       reason="the fused CPU rasterizer could not be built on this machine "
                              "(see the warning; scripts/setup.sh builds it)"),
    pytest.mark.usefixtures("one_torch_thread"),
]


def _scene_grads(g, cam, pose, settings, backend, weights):
    """Image (H, W, 5) and gradients w.r.t. every Gaussian parameter and the pose."""
    params = [t.detach().clone().requires_grad_() if t is not None else None
              for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)]
    pose = pose.detach().clone().requires_grad_()
    gg = Gaussians(*params[:4], params[4])
    r = render(gg, cam, pose, settings.model_copy(update={"backend": backend}))
    img = torch.cat([r.rgb, r.static.depth_sum.unsqueeze(-1), r.alpha.unsqueeze(-1)], -1)
    loss = (img * weights).sum()
    leaves = [p for p in params if p is not None] + [pose]
    return img.detach(), torch.autograd.grad(loss, leaves, allow_unused=True)


def _assert_parity(g, cam, pose, settings, rel=1e-5):
    weights = torch.rand(cam.height, cam.width, 5, generator=torch.Generator().manual_seed(9),
                         dtype=g.means.dtype) - 0.3
    weights[..., 3] *= 0.02  # depth sums are in mm: keep every term of the loss comparable
    ref_img, ref_g = _scene_grads(g, cam, pose, settings, "torch", weights)
    img, grads = _scene_grads(g, cam, pose, settings, "cpp", weights)
    scale = float(ref_img.abs().max().clamp_min(1.0))
    assert float((img - ref_img).abs().max()) <= rel * scale
    for a, b in zip(grads, ref_g):
        if b is None:
            assert a is None or float(a.abs().max()) == 0.0
            continue
        assert torch.isfinite(a).all()
        assert float((a - b).abs().max()) <= rel * float(b.abs().max().clamp_min(1.0))
    return ref_img


@pytest.mark.parametrize("isotropic", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_random_scenes_match_reference_forward_and_gradients(isotropic, dtype):
    cam = colon_camera(61, 47)
    g = random_gaussians(1500, cam, isotropic=isotropic, dtype=dtype,
                         generator=torch.Generator().manual_seed(21 + isotropic))
    pose = torch.eye(4, dtype=dtype)
    pose[:3, 3] = torch.tensor([0.3, -0.2, 0.5], dtype=dtype)
    img = _assert_parity(g, cam, pose, RenderSettings(), rel=1e-5)
    assert 0.3 < float(img[..., 4].mean()) < 0.999  # a dense scene, not an empty image


def test_matches_literal_per_pixel_loop_with_early_termination():
    cam = colon_camera(37, 29)
    g = random_gaussians(120, cam, dtype=F64, scale_mm=(1.0, 6.0), logit_opacity=(0.0, 8.0),
                         generator=torch.Generator().manual_seed(3))
    s = RenderSettings()
    proj = project(g, cam, torch.eye(4, dtype=F64), s)
    rgb, dsum, alpha = rasterize_cpp(proj, cam, s)
    ref = composite_reference(proj, cam, s.alpha_min, s.alpha_max, s.transmittance_min,
                              s.cutoff_sigma)
    assert float(alpha.max()) > 0.999  # some pixels terminate early
    torch.testing.assert_close(rgb, ref[..., :3], atol=1e-12, rtol=0)
    torch.testing.assert_close(dsum, ref[..., 3], atol=1e-10, rtol=0)
    torch.testing.assert_close(alpha, ref[..., 4], atol=1e-12, rtol=0)


def _stack(zs, log_scale, logit, uv=(0.0, 0.0), dtype=F64):
    n = len(zs)
    means = torch.tensor([[uv[0], uv[1], z] for z in zs], dtype=dtype)
    return Gaussians(means=means, log_scales=torch.full((n, 1), float(log_scale), dtype=dtype),
                     logit_opacities=torch.full((n,), float(logit), dtype=dtype),
                     colors=torch.rand(n, 3, dtype=dtype, generator=torch.Generator().manual_seed(n)))


def test_transmittance_early_stop_and_alpha_clamp():
    # six wide, near-opaque layers: alpha is clamped at alpha_max = 0.99 everywhere near the
    # centre, two layers leave T = 1e-4 and the third would go below transmittance_min
    cam = Camera(9, 9, fx=10.0, fy=10.0, cx=4.0, cy=4.0)
    g = _stack([10.0 + k for k in range(6)], math.log(20.0), 8.0)
    s = RenderSettings()
    ref = _assert_parity(g, cam, torch.eye(4, dtype=F64), s)
    assert float(ref[4, 4, 4]) == pytest.approx(0.99 + 0.01 * 0.99, abs=1e-12)
    # the clamp has no gradient: nudging the (clamped) opacities leaves the centre unchanged
    logits = g.logit_opacities.clone().requires_grad_()
    r = render(Gaussians(g.means, g.log_scales, logits, g.colors), cam, torch.eye(4, dtype=F64),
               s.model_copy(update={"backend": "cpp"}))
    (gl,) = torch.autograd.grad(r.alpha[4, 4], logits)
    assert float(gl.abs().max()) == 0.0


def test_empty_tiles_and_empty_scene():
    # a few small Gaussians in one corner: most 8x8 tiles have no pair at all
    cam = Camera(64, 48, fx=40.0, fy=40.0, cx=31.5, cy=23.5)
    zs = [20.0, 21.0, 22.5]
    g = _stack(zs, math.log(0.5), 1.0, uv=(-12.0, -9.0))
    ref = _assert_parity(g, cam, torch.eye(4, dtype=F64), RenderSettings())
    assert float(ref[..., 4].max()) > 0.1
    assert float(ref[24:, 32:, 4].abs().max()) == 0.0  # far tiles stay empty
    # nothing visible at all (all behind the camera): zeros, and zero (not missing) gradients
    g0 = _stack([-5.0, -1.0], 0.0, 1.0)
    params = [g0.means.requires_grad_(), g0.colors.requires_grad_()]
    r = render(g0, cam, torch.eye(4, dtype=F64), RenderSettings(backend="cpp"))
    assert float(r.alpha.detach().abs().max()) == 0.0
    gm, gc = torch.autograd.grad(r.rgb.sum() + r.alpha.sum(), params)
    assert float(gm.abs().max()) == 0.0 and float(gc.abs().max()) == 0.0


def test_gaussians_behind_camera_are_culled_with_zero_finite_gradients():
    cam = colon_camera(24, 18)
    g = random_gaussians(60, cam, dtype=F64, generator=torch.Generator().manual_seed(6))
    means = g.means.clone()
    means[:5, 2] = torch.tensor([0.0, -5.0, 1e-9, 0.5, -1e-3], dtype=F64)
    g2 = Gaussians(means, g.log_scales, g.logit_opacities, g.colors)
    _assert_parity(g2, cam, torch.eye(4, dtype=F64), RenderSettings())
    m = means.clone().requires_grad_()
    r = render(Gaussians(m, g.log_scales, g.logit_opacities, g.colors), cam,
               torch.eye(4, dtype=F64), RenderSettings(backend="cpp"))
    (gm,) = torch.autograd.grad(r.rgb.sum() + r.depth.sum(), [m])
    assert torch.isfinite(gm).all()
    assert float(gm[:5].abs().max()) == 0.0 and float(gm[5:].abs().sum()) > 0


def test_gradients_match_finite_differences():
    # smooth settings (no cut, no skip threshold, no early exit): the image is C^1 in float64
    s = RenderSettings(backend="cpp", cutoff_sigma=math.inf, alpha_min=1e-12,
                       transmittance_min=1e-12, alpha_max=0.9999, tile_size_px=4)
    cam = Camera(13, 11, fx=12.0, fy=13.0, cx=6.2, cy=4.9)
    g = random_gaussians(14, cam, isotropic=False, dtype=F64, scale_mm=(1.0, 4.0),
                         depth_mm=(15.0, 40.0), logit_opacity=(-1.0, 2.0),
                         generator=torch.Generator().manual_seed(12))
    w = torch.randn(11, 13, 5, dtype=F64, generator=torch.Generator().manual_seed(1))

    def loss(means, log_scales, logits, colors, quats):
        r = render(Gaussians(means, log_scales, logits, colors, quats), cam,
                   torch.eye(4, dtype=F64), s)
        return ((r.rgb * w[..., :3]).sum() + 0.05 * (r.static.depth_sum * w[..., 3]).sum()
                + (r.alpha * w[..., 4]).sum())

    inputs = [t.clone().requires_grad_() for t in
              (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)]
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_bit_identical_across_runs_and_thread_counts():
    cam = colon_camera(80, 64)
    g = random_gaussians(4000, cam, generator=torch.Generator().manual_seed(2))
    pose = torch.eye(4)
    w = torch.rand(cam.height, cam.width, 5, generator=torch.Generator().manual_seed(3))
    runs = []
    for threads in (1, 2, 1):
        torch.set_num_threads(threads)
        runs.append(_scene_grads(g, cam, pose, RenderSettings(), "cpp", w))
    for img, grads in runs[1:]:
        assert torch.equal(img, runs[0][0])
        for a, b in zip(grads, runs[0][1]):
            assert (a is None and b is None) or torch.equal(a, b)


def test_auto_picks_the_kernel_on_cpu_and_torch_keeps_the_reference():
    cpu = torch.device("cpu")
    assert resolve_backend(RenderSettings(), cpu) == "cpp"
    assert resolve_backend(RenderSettings(backend="cpp"), cpu) == "cpp"
    assert resolve_backend(RenderSettings(backend="torch"), cpu) == "torch"
    # the reference's own knobs do not change the kernel's image
    cam = colon_camera(40, 30)
    g = random_gaussians(300, cam, dtype=F64, generator=torch.Generator().manual_seed(8))
    a = render(g, cam, torch.eye(4, dtype=F64), RenderSettings(backend="cpp"))
    b = render(g, cam, torch.eye(4, dtype=F64), RenderSettings(backend="torch", chunk_gaussians=3))
    torch.testing.assert_close(a.rgb, b.rgb, atol=1e-12, rtol=0)


def test_failed_build_falls_back_to_torch_and_says_so_once(tmp_path):
    # a real failing build: no usable compiler, fresh build folder
    env = {**os.environ, "CXX": "/bin/false", "ENDOMD_KERNEL_DIR": str(tmp_path / "ext")}
    code = (
        "import logging, torch; logging.basicConfig(level=logging.WARNING)\n"
        "from endomd_batch.splat import RenderSettings, render\n"
        "from endomd_batch.splat.render import resolve_backend\n"
        "from endomd_batch.splat.testing import colon_camera, random_gaussians\n"
        "cam = colon_camera(16, 12); g = random_gaussians(20, cam)\n"
        "for _ in range(3): r = render(g, cam, torch.eye(4), RenderSettings())\n"
        "print('BACKEND', resolve_backend(RenderSettings(), torch.device('cpu')))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "BACKEND torch" in p.stdout
    lines = [ln for ln in p.stderr.splitlines() if "fused CPU rasterizer could not be built" in ln]
    assert len(lines) == 1, p.stderr[-2000:]


def test_a_current_build_is_imported_without_rebuilding_and_a_stale_one_is_not(tmp_path):
    """Run time imports set-up's build directly (no ninja, no lock a killed worker could leave
    behind) only when it was built from today's source, flags and torch."""
    from endomd_batch.splat import raster_cpp as rc

    built = rc.kernel_dir()
    d = tmp_path / "ext"
    d.mkdir()
    for name in (f"{rc.EXT_NAME}.so", rc.TAG_NAME):
        shutil.copy(built / name, d / name)
    mod = rc._import_built(d)
    assert mod is not None and hasattr(mod, "bin_tiles") and hasattr(mod, "backward")
    assert not (d / "lock").exists() and not (d / "build.ninja").exists()  # nothing was built
    (d / rc.TAG_NAME).write_text("0" * 64)  # built from another source
    assert rc._import_built(d) is None
    (d / rc.TAG_NAME).unlink()  # a build of before the tag existed
    assert rc._import_built(d) is None
