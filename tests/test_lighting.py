"""The camera-attached light falloff of the static render (RenderSettings.light_falloff_exponent)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endomd_batch.config import load_config
from endomd_batch.slam.mapper import MapView, StaticMapper
from endomd_batch.splat import Camera, GaussianField, render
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
    for k in (0.0, 0.9):
        cfg = load_config(None, ["device=cpu", "render.backend=torch", "mapping.iterations=0",
                                 f"render.light_falloff_exponent={k}", "densify.pixel_stride_px=1"])
        mapper = StaticMapper(cfg, cam, torch.device("cpu"), np.random.default_rng(0))
        view = MapView.from_numpy(rgb, depth, np.ones((h, w), bool), np.eye(4),
                                  torch.device("cpu"), 0)
        mapper.map_frame(view, [])
        with torch.no_grad():
            out[k] = render(mapper.field, cam, view.world_to_camera, cfg.render).rgb
        stored = mapper.field.colors.detach()
        if k:
            # stored colours are albedo: darker than observed where the wall is near
            assert float(stored.max()) != pytest.approx(float(view.rgb.max()), abs=1e-3)
    assert torch.allclose(out[0.9], out[0.0], atol=2e-3)
