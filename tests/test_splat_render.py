"""Render API: Eq. 6 two-field compositing, background, backend choice, input errors."""

import math

import numpy as np
import pytest
import torch

from endomd_batch.errors import ConfigError, InputError
from endomd_batch.splat import (
    Camera,
    FieldSettings,
    GaussianField,
    Gaussians,
    RenderSettings,
    render,
    render_field,
)
from endomd_batch.splat.render import composite, resolve_backend
from endomd_batch.splat.testing import colon_camera, random_gaussians

F64 = torch.float64
EYE = torch.eye(4, dtype=F64)

pytestmark = pytest.mark.usefixtures("one_torch_thread")



def _scene(seed, n=200, cam=None):
    cam = cam or colon_camera(40, 32)
    return cam, random_gaussians(n, cam, dtype=F64, generator=torch.Generator().manual_seed(seed))


def test_two_fields_composite_exactly_as_eq6():
    cam, static = _scene(1)
    _, transient = _scene(2, n=60)
    r = render([static, transient], cam, EYE)
    s = render_field(static, cam, EYE)
    t = render_field(transient, cam, EYE)
    expect = t.rgb + (1.0 - t.alpha).unsqueeze(-1) * s.rgb
    assert torch.equal(r.rgb, expect)
    assert torch.equal(r.depth, s.depth) and torch.equal(r.alpha, s.alpha)
    assert torch.equal(r.transient.alpha, t.alpha) and torch.equal(r.static_rgb, s.rgb)
    # the transient overlays regardless of depth: it is not depth-sorted with the static field
    assert float((r.transient.alpha > 0.5).float().mean()) > 0.02


def test_one_composite_for_tensors_and_arrays_bit_for_bit():
    """The evaluation rebuilds Eq. 6 from exported numpy renders: the one `composite` must give
    the renderer's float32 bits on arrays too (same operations, same order)."""
    cam, static = _scene(21)
    _, transient = _scene(22, n=60)
    s32 = Gaussians(*(t.float() for t in (static.means, static.log_scales,
                                          static.logit_opacities, static.colors)))
    t32 = Gaussians(*(t.float() for t in (transient.means, transient.log_scales,
                                          transient.logit_opacities, transient.colors)))
    r = render([s32, t32], cam, EYE.float())
    arrays = composite(r.static_rgb.numpy(), r.transient.rgb.numpy(), r.transient.alpha.numpy())
    assert arrays.dtype == np.float32
    assert np.array_equal(arrays, r.rgb.numpy())
    assert torch.equal(composite(r.static_rgb, r.transient.rgb, r.transient.alpha), r.rgb)


def test_composite_gradients_reach_both_fields_and_the_pose():
    cam, static = _scene(3, n=80)
    _, transient = _scene(4, n=30)
    sf = GaussianField.from_tensors(static.means, static.log_scales, static.logit_opacities,
                                    static.colors)
    tf = GaussianField.from_tensors(transient.means, transient.log_scales,
                                    transient.logit_opacities, transient.colors)
    pose = torch.eye(4, dtype=F64, requires_grad=True)
    r = render((sf, tf), cam, pose)
    loss = r.rgb.sum() + r.depth.sum() + r.alpha.sum() + r.transient.alpha.sum()
    loss.backward()
    for f in (sf, tf):
        for p in f.params.values():
            assert p.grad is not None and float(p.grad.abs().sum()) > 0
    assert float(pose.grad.abs().sum()) > 0


def test_one_pose_per_field():
    cam, static = _scene(5)
    _, transient = _scene(6, n=40)
    shifted = EYE.clone()
    shifted[0, 3] = 3.0
    r = render([static, transient], cam, [shifted, EYE])
    assert torch.equal(r.static.rgb, render_field(static, cam, shifted).rgb)
    assert torch.equal(r.transient.rgb, render_field(transient, cam, EYE).rgb)


def test_background_goes_behind_the_static_field_only():
    cam, static = _scene(7, n=30)
    _, transient = _scene(8, n=10)
    bg = (0.1, 0.2, 0.3)
    r = render([static, transient], cam, EYE, RenderSettings(background_rgb=bg))
    s = render_field(static, cam, EYE)
    t = render_field(transient, cam, EYE)
    i_s = s.rgb + (1 - s.alpha).unsqueeze(-1) * torch.tensor(bg, dtype=F64)
    torch.testing.assert_close(r.static_rgb, i_s, atol=1e-15, rtol=0)
    torch.testing.assert_close(r.rgb, t.rgb + (1 - t.alpha).unsqueeze(-1) * i_s, atol=1e-15, rtol=0)


def test_empty_field_renders_background_and_backpropagates():
    cam = colon_camera(16, 12)
    field = GaussianField.empty(FieldSettings(), dtype=F64)
    r = render(field, cam, EYE, RenderSettings(background_rgb=(0.5, 0.5, 0.5)))
    assert r.rgb.shape == (12, 16, 3) and torch.all(r.rgb == 0.5) and torch.all(r.alpha == 0)
    r.rgb.sum().backward()  # no error: connected to the (empty) parameters


def test_everything_culled_renders_zeros():
    cam = colon_camera(16, 12)
    g = Gaussians(torch.tensor([[0.0, 0.0, -10.0]], dtype=F64), torch.zeros(1, 1, dtype=F64),
                  torch.zeros(1, dtype=F64), torch.ones(1, 3, dtype=F64))
    r = render(g, cam, EYE)
    assert torch.all(r.rgb == 0) and torch.all(r.depth == 0)
    assert not bool(r.static.visible.any())


def test_visible_marks_gaussians_that_reach_the_image():
    cam = Camera(20, 20, fx=20.0, fy=20.0, cx=9.5, cy=9.5)
    means = torch.tensor([[0.0, 0.0, 10.0], [100.0, 0.0, 10.0], [0.0, 0.0, 0.5]], dtype=F64)
    g = Gaussians(means, torch.zeros(3, 1, dtype=F64), torch.zeros(3, dtype=F64),
                  torch.ones(3, 3, dtype=F64))
    r = render(g, cam, EYE)
    assert r.static.visible.tolist() == [True, False, False]


def test_bad_inputs_raise_input_errors():
    cam, g = _scene(9, n=5)
    with pytest.raises(InputError, match="4x4"):
        render(g, cam, torch.eye(3, dtype=F64))
    with pytest.raises(InputError, match="non-finite"):
        render(g, cam, torch.full((4, 4), math.nan, dtype=F64))
    with pytest.raises(InputError, match="one or two"):
        render([g, g, g], cam, EYE)
    with pytest.raises(InputError, match="poses"):
        render([g, g], cam, [EYE])
    with pytest.raises(InputError):
        Camera(0, 10, 1.0, 1.0, 0.0, 0.0)
    with pytest.raises(InputError):
        Camera(10, 10, -1.0, 1.0, 0.0, 0.0)


def test_backend_choice():
    cpu = torch.device("cpu")
    from endomd_batch.splat.raster_cpp import kernel_available

    # auto on the CPU: the fused kernel where it builds (setup.sh), else the reference
    assert resolve_backend(RenderSettings(), cpu) == ("cpp" if kernel_available() else "torch")
    assert resolve_backend(RenderSettings(backend="torch"), cpu) == "torch"
    with pytest.raises(ConfigError, match="CUDA"):
        resolve_backend(RenderSettings(backend="gsplat"), cpu)


def test_camera_scaling_keeps_pixel_centres():
    cam = Camera(100, 80, fx=50.0, fy=40.0, cx=49.5, cy=39.5)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (50, 40)
    assert half.cx == pytest.approx(24.5) and half.fx == pytest.approx(25.0)
    torch.testing.assert_close(Camera.from_K(cam.K(F64), 100, 80).K(F64), cam.K(F64))


def test_render_and_gradients_are_deterministic():
    cam, base = _scene(10, n=300)
    outs = []
    for _ in range(2):
        g = Gaussians(*(t.clone().requires_grad_() for t in (base.means, base.log_scales,
                                                             base.logit_opacities, base.colors)))
        r = render(g, cam, EYE)
        (r.rgb.sum() + r.depth.sum() + r.alpha.sum()).backward()
        outs.append((r.rgb.detach(), g.means.grad, g.log_scales.grad, g.colors.grad))
    for a, b in zip(*outs, strict=True):
        assert torch.equal(a, b)


def test_a_few_mapping_steps_fit_a_frame():
    cam = colon_camera(32, 24)
    truth = random_gaussians(150, cam, dtype=F64, generator=torch.Generator().manual_seed(11))
    target = render(truth, cam, EYE)
    start = random_gaussians(150, cam, dtype=F64, generator=torch.Generator().manual_seed(12))
    field = GaussianField.from_tensors(start.means, start.log_scales, start.logit_opacities,
                                       start.colors,
                                       settings=FieldSettings(lr_means_mm=0.1, lr_colors=0.05,
                                                              lr_log_scales=0.02))
    losses = []
    for _ in range(25):
        field.zero_grad()
        r = render(field, cam, EYE)
        loss = (r.rgb - target.rgb).abs().mean() + 0.01 * (r.depth - target.depth).abs().mean()
        loss.backward()
        field.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0] and losses[-1] < min(losses[:5])
