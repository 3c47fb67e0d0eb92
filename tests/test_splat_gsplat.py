"""Backend parity: the gsplat CUDA backend against the PyTorch reference (needs CUDA + gsplat)."""

import pytest
import torch

from endomd_batch.splat import RenderSettings, render
from endomd_batch.splat.testing import colon_camera, random_gaussians

pytestmark = pytest.mark.cuda

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _scene(isotropic):
    cam = colon_camera(96, 80)
    g = random_gaussians(3000, cam, isotropic=isotropic, device="cuda",
                         logit_opacity=(-2.0, 2.0),  # below both backends' alpha clamps
                         generator=torch.Generator().manual_seed(0))
    for name in ("means", "log_scales", "logit_opacities", "colors", "quats"):
        t = getattr(g, name)
        if t is not None:
            t.requires_grad_()
    return cam, g


@needs_cuda
@pytest.mark.parametrize("isotropic", [True, False])
def test_gsplat_matches_torch_backend(isotropic):
    pytest.importorskip("gsplat")
    cam, g = _scene(isotropic)
    pose = torch.eye(4, device="cuda")
    pose[:3, 3] = torch.tensor([0.5, -0.5, 2.0], device="cuda")
    weights = torch.randn(cam.height, cam.width, 5, device="cuda",
                          generator=torch.Generator(device="cuda").manual_seed(1))
    out = {}
    for backend in ("torch", "gsplat"):
        p = pose.clone().requires_grad_()
        r = render(g, cam, p, RenderSettings(backend=backend))
        loss = ((r.rgb * weights[..., :3]).sum() + (r.alpha * weights[..., 3]).sum()
                + 0.01 * (r.static.depth_sum * weights[..., 4]).sum())
        params = [t for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)
                  if t is not None] + [p]
        grads = torch.autograd.grad(loss, params)
        out[backend] = (r, grads)
    (rt, gt), (rg, gg) = out["torch"], out["gsplat"]
    # the backends differ only at each Gaussian's fringe (gsplat cuts at tile-level 3-sigma
    # bounds, ours per pixel): small there, nothing elsewhere
    for a, b in ((rt.rgb, rg.rgb), (rt.alpha, rg.alpha)):
        diff = (a - b).abs()
        assert float(diff.mean()) < 1e-3
        assert float(diff.max()) < 3e-2
    seen = (rt.alpha > 0.5) & (rg.alpha > 0.5)
    assert float((rt.depth - rg.depth)[seen].abs().median()) < 1e-2  # mm
    for a, b in zip(gt, gg, strict=True):
        cos = torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0)
        assert float(cos) > 0.98


@needs_cuda
def test_torch_backend_on_cuda_matches_cpu():
    cam = colon_camera(64, 48)
    g = random_gaussians(2000, cam, generator=torch.Generator().manual_seed(2))
    s = RenderSettings(backend="torch")
    cpu = render(g, cam, torch.eye(4), s)
    gc = type(g)(*(t.cuda() for t in (g.means, g.log_scales, g.logit_opacities, g.colors)))
    gpu = render(gc, cam, torch.eye(4, device="cuda"), s)
    torch.testing.assert_close(gpu.rgb.cpu(), cpu.rgb, atol=1e-4, rtol=0)
    torch.testing.assert_close(gpu.alpha.cpu(), cpu.alpha, atol=1e-4, rtol=0)
