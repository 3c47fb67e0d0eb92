"""The camera-attached light of the static render: falloff with distance
(RenderSettings.light_falloff_exponent) and Lambert's cosine (light_cosine_exponent)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endomd_batch.config import load_config
from endomd_batch.slam.mapper import MapView, StaticMapper
from endomd_batch.splat import Camera, GaussianField, render
from endomd_batch.splat.render import depth_normals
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
    # with the cosine each new Gaussian's factor is divided out again, away from the frame's
    # edge (whose splats are cut off there and overlap fewer neighbours)
    inner = (slice(6, -6), slice(6, -6))
    # (splat depth is up to 0.5 mm off the wall: 0.005 here; without the division 0.03)
    assert torch.allclose(out[0.9, 0.45][inner], out[0.0, 0.0][inner], atol=8e-3)


def _plane_depth(w: int, h: int, cam: Camera, normal: np.ndarray, d: float) -> np.ndarray:
    """z-depth of the plane n·X = d seen by `cam` (camera at the origin)."""
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], -1)
    return d / (rays @ normal)  # X = z·ray on the plane: z = d / (n·ray)


def test_depth_normals_of_a_tilted_plane(one_torch_thread):
    w, h = 60, 50
    cam = Camera(w, h, 45.0, 45.0, 29.5, 24.5)
    n = np.array([0.5, -0.3, -1.0])
    n /= np.linalg.norm(n)  # facing the camera (n·X < 0 on the plane)
    z = _plane_depth(w, h, cam, n, -20.0)
    assert (z > 0).all()
    got = depth_normals(torch.from_numpy(z).float(), cam).numpy()
    np.testing.assert_allclose(got.reshape(-1, 3), np.broadcast_to(n, (w * h, 3)), atol=1e-4)


def test_depth_normals_keep_to_one_side_of_an_occlusion_edge(one_torch_thread):
    w, h = 40, 30
    cam = Camera(w, h, 30.0, 30.0, 19.5, 14.5)
    z = torch.full((h, w), 20.0)
    z[:, 20:] = 30.0  # a frontal fold in front of a frontal wall
    z[5:8, 5:8] = 0.0  # a hole
    n = depth_normals(z, cam, min_cos=0.1)
    front = torch.tensor([0.0, 0.0, -1.0])
    # the pixels beside the step take the flat side: no tilt on either side of the silhouette
    for u in (18, 19, 20, 21):
        assert torch.allclose(n[15, u], front, atol=1e-5), u
    assert torch.all(n[5:8, 5:8] == 0)  # no depth, no normal
    # a wall steeper than min_cos gets no normal either
    uu = torch.arange(w, dtype=torch.float32).expand(h, w)
    ramp = 10.0 + 2.0 * uu  # a steep wall
    n0 = depth_normals(ramp, cam, min_cos=0.0)
    ray = torch.tensor([(20 - cam.cx) / cam.fx, (15 - cam.cy) / cam.fy, 1.0])
    c0 = float((n0[15, 20] @ ray).abs() / ray.norm())
    assert 0.05 < c0 < 0.95
    assert float(depth_normals(ramp, cam, min_cos=c0 - 0.02)[15, 20].norm()) == pytest.approx(1.0)
    assert float(depth_normals(ramp, cam, min_cos=c0 + 0.02)[15, 20].norm()) == 0.0


@pytest.mark.parametrize("tilt_deg", [0.0, 40.0, 70.0])
def test_a_gaussian_with_a_normal_renders_times_its_cosine(tilt_deg, one_torch_thread):
    cam = Camera(33, 33, 30.0, 30.0, 16.0, 16.0)
    s = RenderSettings(light_cosine_exponent=0.5, light_cosine_min=0.1)
    t = np.radians(tilt_deg)
    g = _one_gaussian(20.0)
    shaded = GaussianField.from_tensors(
        means=g.means.detach(), log_scales=g.log_scales.detach(),
        logit_opacities=g.logit_opacities.detach(), colors=g.colors.detach(),
        normals=torch.tensor([[np.sin(t), 0.0, -np.cos(t)]], dtype=torch.float32))
    w2c = torch.eye(4)
    ref = render(g, cam, w2c, s).rgb[16, 16]  # no normals: unshaded
    got = render(shaded, cam, w2c, s).rgb[16, 16]
    assert torch.allclose(got / ref, torch.full((3,), float(np.cos(t)) ** 0.5), rtol=1e-4)
    # the normal is data, not a parameter: no gradient reaches it
    shaded.zero_grad()
    render(shaded, cam, w2c, s).rgb.sum().backward()
    assert not shaded.normals.requires_grad and shaded.normals.grad is None
    assert shaded.colors.grad is not None


def test_densified_normals_are_the_world_normal_at_any_pose(one_torch_thread):
    """A tilted wall seen from a rotated, shifted camera: the stored normals are the wall's
    world normal, and the render at another pose shades each Gaussian by its true cosine."""
    from endomd_batch.geometry.se3 import exp_so3
    from endomd_batch.splat.render import lambert, lit

    w, h, f = 48, 40, 40.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    cam = Camera.from_K(K, w, h)
    rng = np.random.default_rng(3)
    R_c2w = exp_so3(rng.standard_normal(3) * 0.3)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R_c2w, [3.0, -2.0, 5.0]
    n_cam = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    z = _plane_depth(w, h, cam, n_cam, -20.0).astype(np.float32)
    cfg = load_config(None, ["device=cpu", "render.backend=torch", "mapping.iterations=0",
                             "render.light_cosine_exponent=0.45", "densify.pixel_stride_px=1"])
    mapper = StaticMapper(cfg, cam, torch.device("cpu"), np.random.default_rng(0))
    view = MapView.from_numpy(np.full((h, w, 3), 128, np.uint8), z, np.ones((h, w), bool), c2w,
                              torch.device("cpu"), 0)
    mapper.map_frame(view, [])
    n_world = torch.tensor(R_c2w @ n_cam, dtype=torch.float32)
    got = mapper.field.normals.detach()
    assert torch.allclose(got, n_world.expand_as(got), atol=1e-4)
    # from a second pose the factor lit() applies is the true cosine of each Gaussian
    c2w_b = c2w.copy()
    c2w_b[:3, 3] += R_c2w @ np.array([4.0, 1.0, -3.0])
    w2c_b = torch.tensor(np.linalg.inv(c2w_b), dtype=torch.float32)
    rel = mapper.field.means.detach() @ w2c_b[:3, :3].T + w2c_b[:3, 3]
    want = lambert(n_world.expand_as(rel) @ w2c_b[:3, :3].T, rel, cfg.render)
    shaded = lit(mapper.field, w2c_b, cfg.render).colors.detach()
    factor = shaded[:, 0] / mapper.field.colors.detach()[:, 0]
    assert float(want.min()) < 0.97 * float(want.max())  # the second view sees varied angles
    assert torch.allclose(factor, want, rtol=1e-4)
