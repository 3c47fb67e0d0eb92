"""Densification from RGB-D frames and pruning, with the optimiser kept aligned."""

import math

import pytest
import torch

from endomd_batch.errors import InputError
from endomd_batch.splat import (
    Camera,
    DensifySettings,
    FieldSettings,
    GaussianField,
    PruneSettings,
    render,
)
from endomd_batch.splat.densify import densify_from_frame, densify_mask, prune_mask
from endomd_batch.splat.field import remove_gaussians

F64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_torch_thread")



def _frame(cam, depth=40.0):
    rgb = torch.rand(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(0),
                     dtype=F64)
    d = torch.full((cam.height, cam.width), depth, dtype=F64)
    d[0, :] = 0.0  # invalid rows: no depth, clipped, NaN
    d[1, :] = 100.0
    d[2, 0] = math.nan
    return rgb, d


def _pose():
    w2c = torch.eye(4, dtype=F64)
    a = math.radians(20)
    w2c[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                                [-math.sin(a), 0, math.cos(a)]], dtype=F64)
    w2c[:3, 3] = torch.tensor([3.0, -2.0, 5.0], dtype=F64)
    return w2c


def test_densify_an_empty_map_backprojects_every_valid_pixel():
    cam = Camera(24, 18, fx=20.0, fy=22.0, cx=11.5, cy=8.5)
    rgb, depth = _frame(cam)
    field = GaussianField.empty(FieldSettings(), dtype=F64)
    pose = _pose()
    n = densify_from_frame(field, rgb, depth, cam, pose, DensifySettings())
    assert n == 24 * 16 - 1 == len(field)
    # each Gaussian sits on its pixel's ray at the observed depth
    p_cam = field.means.detach() @ pose[:3, :3].T + pose[:3, 3]
    assert torch.allclose(p_cam[:, 2], torch.full((n,), 40.0, dtype=F64))
    u = p_cam[:, 0] / p_cam[:, 2] * cam.fx + cam.cx
    v = p_cam[:, 1] / p_cam[:, 2] * cam.fy + cam.cy
    assert torch.allclose(u, u.round(), atol=1e-9) and torch.allclose(v, v.round(), atol=1e-9)
    torch.testing.assert_close(field.colors.detach()[0], rgb[2, 1])  # (2, 0) is NaN
    torch.testing.assert_close(field.scales().detach()[:, 0],
                               torch.full((n,), 40.0 / cam.focal_mean, dtype=F64))
    torch.testing.assert_close(field.opacities().detach(), torch.full((n,), 0.5, dtype=F64))
    # and the map now explains the frame
    r = render(field, cam, pose)
    assert float(r.alpha.detach()[4:-2, 2:-2].min()) > 0.95
    torch.testing.assert_close(r.depth.detach()[4:-2, 2:-2],
                               torch.full_like(r.depth[4:-2, 2:-2], 40.0), atol=1e-6, rtol=0)


def test_densify_only_where_the_render_does_not_explain_the_frame():
    depth = torch.full((12, 16), 30.0, dtype=F64)
    alpha = torch.ones(12, 16, dtype=F64)
    rdepth = depth + torch.linspace(-0.1, 0.1, 16, dtype=F64)  # median |error| about 0.05 mm
    alpha[3, 4] = 0.2  # a hole in the silhouette
    rdepth[6, 6] = 45.0  # rendered surface behind the observation (something new in front)
    rdepth[7, 7] = 10.0  # rendered surface in front: not densified
    mask = densify_mask(depth, DensifySettings(), alpha, rdepth)
    assert mask.nonzero().tolist() == [[3, 4], [6, 6]]


def test_densify_stride_cap_and_anisotropic_fields():
    cam = Camera(20, 20, fx=20.0, fy=20.0, cx=9.5, cy=9.5)
    rgb = torch.rand(20, 20, 3, dtype=F64)
    depth = torch.full((20, 20), 25.0, dtype=F64)
    s = DensifySettings(pixel_stride_px=2, max_new_gaussians=30)
    field = GaussianField.empty(FieldSettings(isotropic=False), dtype=F64)
    n = densify_from_frame(field, rgb, depth, cam, torch.eye(4, dtype=F64), s)
    assert n == 30 and field.quats.shape == (30, 4) and field.log_scales.shape == (30, 3)
    torch.testing.assert_close(field.scales().detach(),
                               torch.full((30, 3), 2 * 25.0 / 20.0, dtype=F64))
    with pytest.raises(InputError, match="depth"):
        densify_from_frame(field, rgb, depth[:10], cam, torch.eye(4, dtype=F64), s)


def test_densify_after_optimising_keeps_moments_aligned():
    cam = Camera(12, 10, fx=12.0, fy=12.0, cx=5.5, cy=4.5)
    rgb = torch.rand(10, 12, 3, dtype=F64)
    depth = torch.full((10, 12), 30.0, dtype=F64)
    field = GaussianField.empty(FieldSettings(), dtype=F64)
    densify_from_frame(field, rgb, depth, cam, torch.eye(4, dtype=F64),
                       DensifySettings(pixel_stride_px=4, scale_factor=0.2))  # leaves holes
    n0 = len(field)
    for _ in range(2):
        field.zero_grad()
        r = render(field, cam, torch.eye(4, dtype=F64))
        (r.rgb - rgb).abs().mean().backward()
        field.step()
    r = render(field, cam, torch.eye(4, dtype=F64))
    n_new = densify_from_frame(field, rgb, depth, cam, torch.eye(4, dtype=F64), DensifySettings(), r)
    assert n_new > 0 and len(field) == n0 + n_new
    for p in field.params.values():
        st = field.optimizer.state[p]
        assert st["exp_avg"].shape == p.shape
        assert bool((st["exp_avg"][n0:] == 0).all()) and bool((st["exp_avg"][:n0] != 0).any())


def test_prune_low_opacity_too_large_and_non_finite():
    n = 6
    field = GaussianField.from_tensors(
        means=torch.zeros(n, 3, dtype=F64),
        log_scales=torch.tensor([[0.0], [0.0], [math.log(20.0)], [0.0], [0.0], [0.0]], dtype=F64),
        logit_opacities=torch.tensor([0.0, -8.0, 0.0, 0.0, math.nan, 1.0], dtype=F64),
        colors=torch.tensor([[0.5] * 3] * 3 + [[math.inf, 0, 0]] + [[0.5] * 3] * 2, dtype=F64),
    )
    s = PruneSettings(min_opacity=0.005, max_scale_mm=10.0)
    assert prune_mask(field, s).tolist() == [False, True, True, True, True, False]
    remove_gaussians(field, prune_mask(field, s))
    assert len(field) == 2 and not prune_mask(field, s).any()
    assert float(field.logit_opacities.detach()[1]) == 1.0  # the kept rows, in order


def test_static_strategy_densifies_before_a_frame_and_prunes_on_its_schedule():
    """The strategy's hooks: `before_frame` adds what `densify_from_frame` would, `after_frame`
    asks for the prune mask only on every `prune_every_frames`-th mapped frame."""
    from endomd_batch.splat.strategy import DensifyPruneStrategy

    cam = Camera(16, 12, fx=12.0, fy=12.0, cx=7.5, cy=5.5)
    rgb = torch.full((12, 16, 3), 0.5, dtype=F64)
    depth = torch.full((12, 16), 30.0, dtype=F64)
    strategy = DensifyPruneStrategy(DensifySettings(), PruneSettings(min_opacity=0.6),
                                    prune_every_frames=3)
    field = GaussianField.empty(FieldSettings(), dtype=F64)
    ref = GaussianField.empty(FieldSettings(), dtype=F64)
    n = strategy.before_frame(field, rgb, depth, cam, torch.eye(4, dtype=F64))
    assert n == densify_from_frame(ref, rgb, depth, cam, torch.eye(4, dtype=F64),
                                   DensifySettings()) > 0
    for name, p in field.params.items():
        assert torch.equal(p, ref.params[name])
    # initial opacity below min_opacity: all would go, but only on the schedule
    assert [strategy.after_frame(field, k) is None for k in (1, 2, 3, 4, 6)] == [
        True, True, False, True, False]
    assert bool(strategy.after_frame(field, 3).all())
