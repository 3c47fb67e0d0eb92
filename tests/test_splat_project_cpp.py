"""The fused kernel's EWA projection against the PyTorch projection (`project.project`): the same
visible set, outputs and gradients (parameters and pose) on scenes with every culling case and the
field-of-view clamp, finite differences, and bit-identical results for any thread count."""

import math

import pytest
import torch

from endomd_batch.splat import Gaussians, RenderSettings
from endomd_batch.splat.project import fov_limits, project
from endomd_batch.splat.project_cpp import project_fused
from endomd_batch.splat.raster_cpp import load_kernel
from endomd_batch.splat.testing import colon_camera, random_gaussians

pytestmark = pytest.mark.skipif(load_kernel() is None,
                                reason="the fused CPU kernel could not be built on this machine")

OUTPUTS = ("means2d", "conics", "depths", "log_opacities", "colors")


def _pose(dtype):
    """A general rigid world-to-camera: 0.2 rad about a tilted axis, then a shift."""
    axis = torch.tensor([0.3, -0.8, 0.5], dtype=torch.float64)
    axis = axis / axis.norm()
    k = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = torch.eye(3, dtype=torch.float64) + math.sin(0.2) * k + (1 - math.cos(0.2)) * k @ k
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3], pose[:3, 3] = rot, torch.tensor([0.4, -0.3, 1.5])
    return pose.to(dtype)


def _edge_scene(cam, isotropic, dtype, n=2000, scales3=True):
    """Random colon-like Gaussians plus ones behind the camera, beyond the far plane (80 mm in
    the settings below), too transparent to reach alpha_min, outside the image, and large ones
    beside the image whose x/z or y/z is clamped but whose footprint still reaches it."""
    gen = torch.Generator().manual_seed(5 + isotropic)
    g = random_gaussians(n, cam, isotropic=isotropic, dtype=dtype, generator=gen)
    m = 40
    z = torch.rand(m, generator=gen, dtype=dtype) * 30 + 20
    side = torch.stack([torch.full((m,), 1.0, dtype=dtype), torch.rand(m, generator=gen, dtype=dtype) - 0.5], 1)
    lim_xp = fov_limits(cam)[1]
    extra = {
        "behind": torch.stack([torch.zeros_like(z), torch.zeros_like(z), -z], 1),
        "far": torch.stack([torch.zeros_like(z), torch.zeros_like(z), z + 100], 1),
        "outside": torch.cat([side * z[:, None] * 4.0, z[:, None]], 1),
        "clamped": torch.cat([side * z[:, None] * (lim_xp * 1.15), z[:, None]], 1),
    }
    means = torch.cat([g.means, *extra.values()])
    k = len(extra) * m
    log_s = torch.cat([g.log_scales, torch.full((k, g.log_scales.shape[1]), math.log(0.3), dtype=dtype)])
    log_s[-m:] = math.log(6.0)  # the clamped ones are wide enough to reach the image
    logits = torch.cat([g.logit_opacities, torch.full((k,), 1.0, dtype=dtype)])
    logits[:m] = -9.0  # the first of the random ones: below alpha_min everywhere
    colors = torch.cat([g.colors, torch.rand(k, 3, generator=gen, dtype=dtype)])
    quats = None
    if not isotropic:
        quats = torch.cat([g.quats, torch.randn(k, 4, generator=gen, dtype=dtype)])
        if not scales3:
            log_s = log_s[:, :1].contiguous()
    return Gaussians(means, log_s, logits, colors, quats)


def _with_grad(g):
    return Gaussians(*[t.detach().clone().requires_grad_() if t is not None else None
                       for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)])


def _grads(proj_fn, g, cam, pose, settings, weights=None):
    g = _with_grad(g)
    pose = pose.detach().clone().requires_grad_()
    p = proj_fn(g, cam, pose, settings)
    if weights is None:
        gen = torch.Generator().manual_seed(11)
        weights = [torch.randn(getattr(p, k).shape, generator=gen, dtype=g.means.dtype)
                   for k in OUTPUTS]
    loss = sum((w * getattr(p, k)).sum() for w, k in zip(weights, OUTPUTS))
    leaves = [t for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)
              if t is not None] + [pose]
    return p, torch.autograd.grad(loss, leaves), weights


def _fused(g, cam, pose, settings):
    return project_fused(g, cam, pose, settings, load_kernel())


def _rel(a, b):
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max()) / max(float(b.abs().max()), 1e-30)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
@pytest.mark.parametrize("kind", ["isotropic", "anisotropic", "quats with one scale"])
def test_matches_pytorch_projection(kind, dtype, tol):
    cam = colon_camera(96, 77)
    g = _edge_scene(cam, kind == "isotropic", dtype, scales3=kind == "anisotropic")
    s = RenderSettings(far_mm=80.0)
    pose = _pose(dtype)
    ref, ref_g, w = _grads(project, g, cam, pose, s)
    out, out_g, _ = _grads(_fused, g, cam, pose, s, w)
    assert torch.equal(out.index, ref.index)
    n = g.means.shape[0]
    kept = set(out.index.tolist())
    # every culling case happened, and clamped Gaussians were kept
    assert not kept & set(range(n - 160, n - 80))  # behind the camera, beyond the far plane
    assert not kept & set(range(40))  # too transparent
    assert not kept & set(range(n - 80, n - 40))  # outside the image
    assert len(kept & set(range(n - 40, n))) > 10  # beside it, clamped, reaching it
    assert 0.3 * n < len(kept) < n
    for k in OUTPUTS + ("level", "extent_px"):
        assert _rel(getattr(out, k), getattr(ref, k)) <= tol, k
    names = ["means", "log_scales", "logits", "colors"] + ["quats"] * (kind != "isotropic")
    for name, a, b in zip(names + ["pose"], out_g, ref_g):
        assert torch.isfinite(a).all()
        if name == "quats" and kind == "quats with one scale":
            # s² I in any frame: the rotation does not matter, both are rounding noise around 0
            assert float(a.abs().max()) <= tol * float(out_g[0].abs().max())
            continue
        assert _rel(a, b) <= tol, name


def test_gradients_match_finite_differences():
    cam = colon_camera(40, 32)
    g = random_gaussians(40, cam, isotropic=False, dtype=torch.float64,
                         generator=torch.Generator().manual_seed(2))
    s = RenderSettings()
    pose = _pose(torch.float64)
    keep = project(g, cam, pose, s).index  # the visible ones (none within 1e-6 of an edge)
    g = Gaussians(*[t[keep] for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)])
    assert project(g, cam, pose, s).index.numel() == keep.numel() > 20
    ext = load_kernel()

    def f(means, log_s, logits, colors, quats, w2c):
        p = project_fused(Gaussians(means, log_s, logits, colors, quats), cam, w2c, s, ext)
        return tuple(getattr(p, k) for k in OUTPUTS)

    inputs = tuple(t.detach().clone().requires_grad_()
                   for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats, pose))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_bit_identical_for_any_thread_count():
    cam = colon_camera(96, 77)
    g = _edge_scene(cam, False, torch.float32, n=5000)  # several of the pose's 512-chunks
    s = RenderSettings(far_mm=80.0)
    before = torch.get_num_threads()
    try:
        runs = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            p, grads, _ = _grads(_fused, g, cam, _pose(torch.float32), s)
            runs.append([getattr(p, k) for k in OUTPUTS] + list(grads))
    finally:
        torch.set_num_threads(before)
    assert p.index.numel() > 2000
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other))


def test_nothing_visible_gives_zero_finite_gradients():
    cam = colon_camera(40, 32)
    means = torch.tensor([[0.0, 0.0, -5.0], [1.0, 0.0, 0.5]], dtype=torch.float64)
    g = Gaussians(means, torch.zeros(2, 1, dtype=torch.float64), torch.ones(2, dtype=torch.float64),
                  torch.rand(2, 3, dtype=torch.float64))
    p, grads, _ = _grads(_fused, g, cam, torch.eye(4, dtype=torch.float64), RenderSettings())
    assert p.index.numel() == 0
    for t in grads:
        assert torch.isfinite(t).all() and float(t.abs().max()) == 0.0
