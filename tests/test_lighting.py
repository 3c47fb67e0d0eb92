"""The camera-attached light of the static render: falloff with distance
(RenderSettings.light_falloff_exponent) and Lambert's cosine (light_cosine_exponent)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endomd_batch.config import load_config
from endomd_batch.slam.mapper import MapView, StaticMapper
from endomd_batch.splat import Camera, GaussianField, render
from endomd_batch.splat.render import incidence_cosine, shading
from endomd_batch.splat.settings import RenderSettings


def _one_gaussian(z: float) -> GaussianField:
    return GaussianField.from_tensors(
        means=torch.tensor([[0.0, 0.0, z]]), log_scales=torch.tensor([[float(np.log(0.02 * z))]]),
        logit_opacities=torch.tensor([3.0]), colors=torch.tensor([[0.4, 0.3, 0.2]]))


@pytest.mark.parametrize("exponent", [0.0, 0.9, 2.0])
def test_colour_scales_with_distance_to_the_camera(exponent, one_torch_thread):
    cam = Camera(33, 33, 30.0, 30.0, 16.0, 16.0)
    s = RenderSettings(light_falloff_exponent=exponent, light_reference_mm=20.0)
    w2c = torch.eye(4)
    near = render(_one_gaussian(10.0), cam, w2c, s).rgb[16, 16]
    far = render(_one_gaussian(40.0), cam, w2c, s).rgb[16, 16]
    ref = render(_one_gaussian(20.0), cam, w2c, s).rgb[16, 16]
    # the same Gaussian (scale ∝ z) covers the same pixels at every distance
    off = render(_one_gaussian(20.0), cam, w2c, RenderSettings()).rgb[16, 16]
    assert torch.allclose(ref, off, rtol=1e-5)  # the reference distance renders as stored
    assert torch.allclose(near / ref, torch.full((3,), 2.0 ** exponent), rtol=1e-3)
    assert torch.allclose(far / ref, torch.full((3,), 0.5 ** exponent), rtol=1e-3)


def test_new_static_gaussians_render_back_to_the_observed_colours(one_torch_thread):
    """Densification stores colour / falloff, so the first render of a frame shows the frame."""
    w, h, f = 48, 40, 40.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    cam = Camera.from_K(K, w, h)
    vv, uu = np.mgrid[0:h, 0:w]
    depth = (15.0 + 0.4 * uu).astype(np.float32)  # a slanted wall: distance varies 2×
    rgb = np.stack([120 + 60 * np.sin(uu * 0.5), 90 + 0 * uu, 70 + 40 * np.cos(vv * 0.4)],
                   -1).astype(np.uint8)
    out = {}
    for k, kc in ((0.0, 0.0), (0.9, 0.0), (0.9, 0.45)):
        cfg = load_config(None, ["device=cpu", "render.backend=torch", "mapping.iterations=0",
                                 f"render.light_falloff_exponent={k}",
                                 f"render.light_cosine_exponent={kc}", "densify.pixel_stride_px=1"])
        mapper = StaticMapper(cfg, cam, torch.device("cpu"), np.random.default_rng(0))
        view = MapView.from_numpy(rgb, depth, np.ones((h, w), bool), np.eye(4),
                                  torch.device("cpu"), 0)
        mapper.map_frame(view, [])
        with torch.no_grad():
            out[k, kc] = render(mapper.field, cam, view.world_to_camera, cfg.render).rgb
        stored = mapper.field.colors.detach()
        if k:
            # stored colours are albedo: darker than observed where the wall is near
            assert float(stored.max()) != pytest.approx(float(view.rgb.max()), abs=1e-3)
    assert torch.allclose(out[0.9, 0.0], out[0.0, 0.0], atol=2e-3)
    # with the cosine the render's own depth gives the shading back, away from the frame's edge
    # (no normal within 2 px of it, and splats from there overlap the next pixels)
    inner = (slice(6, -6), slice(6, -6))
    # (splat depth is up to 0.5 mm off the wall: 0.005 here; without the division 0.03)
    assert torch.allclose(out[0.9, 0.45][inner], out[0.0, 0.0][inner], atol=8e-3)


def _plane_depth(w: int, h: int, cam: Camera, normal: np.ndarray, d: float) -> np.ndarray:
    """z-depth of the plane n·X = d seen by `cam` (camera at the origin)."""
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], -1)
    return d / (rays @ normal)  # X = z·ray on the plane: z = d / (n·ray)


def test_incidence_cosine_of_a_tilted_plane(one_torch_thread):
    w, h = 60, 50
    cam = Camera(w, h, 45.0, 45.0, 29.5, 24.5)
    n = np.array([0.5, -0.3, -1.0])
    n /= np.linalg.norm(n)
    z = _plane_depth(w, h, cam, n, -20.0)
    assert (z > 0).all()
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], -1)
    truth = np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)
    got = incidence_cosine(torch.from_numpy(z).float(), cam).numpy()
    inner = (slice(2, -2), slice(2, -2))  # the stencil reaches 2 px
    np.testing.assert_allclose(got[inner], truth[inner], atol=2e-4)
    assert truth.min() < 0.75 < truth.max()  # the test spans a real range of angles


def test_incidence_cosine_is_one_without_depth_and_shading_is_floored(one_torch_thread):
    w, h = 40, 30
    cam = Camera(w, h, 30.0, 30.0, 19.5, 14.5)
    n = np.array([0.99, 0.0, -0.14])  # nearly edge-on: cos ≈ 0.1 or less
    z = torch.from_numpy(_plane_depth(w, h, cam, n / np.linalg.norm(n), -5.0)).float().abs()
    z[10:14, 10:14] = 0.0
    cos = incidence_cosine(z, cam)
    assert torch.all(cos[9:15, 9:15][z[9:15, 9:15] == 0] == 1.0)
    assert float(cos[10, 8]) == 1.0  # a neighbour 2 px away has no depth
    s = RenderSettings(light_cosine_exponent=0.5, light_cosine_min=0.2)
    f = shading(z, cam, s)
    known = cos < 1.0
    assert float(cos[known].min()) < 0.2
    assert torch.allclose(f[known], cos[known].clamp_min(0.2) ** 0.5)


def test_render_shades_the_static_field_only(one_torch_thread):
    """The cosine multiplies the static render; the transient field composites unshaded."""
    w, h = 32, 24
    cam = Camera(w, h, 28.0, 28.0, 15.5, 11.5)
    vv, uu = np.mgrid[0:h:2, 0:w:2]
    n = np.array([0.6, 0.0, -1.0]) / np.linalg.norm([0.6, 0.0, -1.0])
    z = _plane_depth(w, h, cam, n, -15.0)[::2, ::2]
    x = (uu - cam.cx) / cam.fx * z
    y = (vv - cam.cy) / cam.fy * z
    means = torch.tensor(np.stack([x, y, z], -1).reshape(-1, 3), dtype=torch.float32)
    k = means.shape[0]
    wall = GaussianField.from_tensors(
        means=means, log_scales=torch.full((k, 1), float(np.log(1.2 * z.mean() / cam.fx))),
        logit_opacities=torch.full((k,), 4.0), colors=torch.full((k, 3), 0.5))
    w2c = torch.eye(4)
    plain = render(wall, cam, w2c, RenderSettings())
    s = RenderSettings(light_cosine_exponent=1.0)
    shaded = render(wall, cam, w2c, s)
    expect = plain.static_rgb * shading(plain.depth, cam, s).unsqueeze(-1)
    assert torch.allclose(shaded.static_rgb, expect, atol=1e-6)
    inner = shaded.static_rgb[6:-6, 6:-6]
    darker = (plain.static_rgb[6:-6, 6:-6] - inner).detach()
    assert float(darker.min()) > 0.0 and float(darker.mean()) > 0.05  # a tilted wall is darker
    both = render([wall, wall], cam, [w2c, w2c], s)
    assert torch.allclose(both.transient.rgb, plain.static.rgb, atol=1e-6)
