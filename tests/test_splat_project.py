"""EWA projection: analytic means and covariances, culling, pose and quaternion conventions."""

import math

import pytest
import torch
from pydantic import ValidationError

from endomd_batch.splat import (
    Camera,
    DensifySettings,
    FieldSettings,
    Gaussians,
    PruneSettings,
    RenderSettings,
)
from endomd_batch.splat.project import project, quat_to_rotmat

F64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_torch_thread")



def _rot_z(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                        dtype=F64)


def test_mean_and_covariance_of_an_isotropic_gaussian():
    cam = Camera(64, 48, fx=50.0, fy=60.0, cx=31.5, cy=23.5)
    g = Gaussians(torch.tensor([[2.0, -1.0, 20.0]], dtype=F64),
                  torch.tensor([[math.log(0.5)]], dtype=F64),
                  torch.tensor([0.0], dtype=F64), torch.zeros(1, 3, dtype=F64))
    p = project(g, cam, torch.eye(4, dtype=F64), RenderSettings())
    x, y, z = 2.0, -1.0, 20.0
    torch.testing.assert_close(p.means2d[0], torch.tensor([50 * x / z + 31.5, 60 * y / z + 23.5],
                                                          dtype=F64))
    J = torch.tensor([[50 / z, 0, -50 * x / z**2], [0, 60 / z, -60 * y / z**2]], dtype=F64)
    cov = 0.25 * J @ J.T + 0.3 * torch.eye(2, dtype=F64)
    inv = torch.linalg.inv(cov)
    torch.testing.assert_close(p.conics[0], torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]]))
    assert float(p.depths[0]) == z
    assert float(p.log_opacities[0]) == pytest.approx(math.log(0.5))


def test_anisotropic_covariance_with_rotation_and_pose():
    cam = Camera(64, 48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
    q = torch.tensor([[0.9, 0.1, -0.3, 0.2]], dtype=F64)
    scales = torch.tensor([[0.5, 1.5, 0.2]], dtype=F64)
    mean_w = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
    w2c = torch.eye(4, dtype=F64)
    w2c[:3, :3] = _rot_z(30.0)
    w2c[:3, 3] = torch.tensor([0.5, -1.0, 25.0], dtype=F64)
    g = Gaussians(mean_w, scales.log(), torch.zeros(1, dtype=F64), torch.zeros(1, 3, dtype=F64), q)
    p = project(g, cam, w2c, RenderSettings(lowpass_px2=0.0))
    Rq = quat_to_rotmat(q)[0]
    cov_w = Rq @ torch.diag(scales[0] ** 2) @ Rq.T
    R = w2c[:3, :3]
    pc = R @ mean_w[0] + w2c[:3, 3]
    x, y, z = pc.tolist()
    J = torch.tensor([[50 / z, 0, -50 * x / z**2], [0, 50 / z, -50 * y / z**2]], dtype=F64)
    cov2 = J @ R @ cov_w @ R.T @ J.T
    inv = torch.linalg.inv(cov2)
    torch.testing.assert_close(p.conics[0], torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]]))
    torch.testing.assert_close(p.means2d[0], torch.tensor([50 * x / z + 32, 50 * y / z + 24],
                                                          dtype=F64))


def test_quaternions_are_w_first_and_normalised():
    R = quat_to_rotmat(torch.tensor([[2.0, 0.0, 0.0, 0.0], [math.cos(math.pi / 12), 0, 0,
                                                              math.sin(math.pi / 12)]], dtype=F64))
    torch.testing.assert_close(R[0], torch.eye(3, dtype=F64))
    torch.testing.assert_close(R[1], _rot_z(30.0))


def test_culling_near_far_opacity_and_off_image():
    cam = Camera(32, 32, fx=30.0, fy=30.0, cx=15.5, cy=15.5)
    means = torch.tensor([[0, 0, 10.0], [0, 0, 0.5], [0, 0, 2e4], [0, 0, 10.0], [50, 0, 10.0],
                          [-2.2, 0, 10.0]], dtype=F64)
    logits = torch.tensor([0.0, 0.0, 0.0, -8.0, 0.0, 0.0], dtype=F64)  # sigmoid(-8) < 1/255
    g = Gaussians(means, torch.full((6, 1), math.log(0.1), dtype=F64), logits,
                  torch.zeros(6, 3, dtype=F64))
    p = project(g, cam, torch.eye(4, dtype=F64), RenderSettings())
    # index 5 projects to u = 8.9: inside; 4 projects to u = 165: outside
    assert p.index.tolist() == [0, 5]


def test_projection_gradients_wrt_pose_and_parameters():
    cam = Camera(32, 32, fx=30.0, fy=28.0, cx=15.0, cy=16.0)
    gen = torch.Generator().manual_seed(0)
    means = torch.randn(5, 3, generator=gen, dtype=F64) + torch.tensor([0, 0, 20.0], dtype=F64)
    log_s = torch.randn(5, 3, generator=gen, dtype=F64) * 0.3
    quats = torch.randn(5, 4, generator=gen, dtype=F64)
    pose = torch.eye(4, dtype=F64)
    pose[:3, :3] = _rot_z(10.0)

    def f(means, log_s, quats, pose):
        g = Gaussians(means, log_s, torch.zeros(5, dtype=F64), torch.zeros(5, 3, dtype=F64), quats)
        p = project(g, cam, pose, RenderSettings())
        return p.means2d, p.conics, p.depths

    inputs = [t.clone().requires_grad_() for t in (means, log_s, quats, pose)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_settings_reject_unknown_keys_and_have_documented_defaults():
    for model in (RenderSettings, FieldSettings, DensifySettings, PruneSettings):
        model()  # every field has a default
        for name, info in model.model_fields.items():
            assert info.description, f"{model.__name__}.{name} lacks a description"
        with pytest.raises(ValidationError):
            model(not_a_setting=1)
        assert model.model_validate(model().model_dump()) == model()
    with pytest.raises(ValidationError):
        RenderSettings(backend="vulkan")
    assert RenderSettings().alpha_max == 0.99 and RenderSettings().lowpass_px2 == 0.3
