"""geometry/pinhole.py: projection inverts back-projection, numpy and torch agree bit for bit,
and back-projection equals rays × depth exactly (what lets every caller share it)."""

import numpy as np
import pytest
import torch

from endomd_batch.device import resolve_device
from endomd_batch.errors import ConfigError
from endomd_batch.geometry.pinhole import backproject, intrinsics_of, pixel_grid, project, rays

K = np.array([[210.5, 0.0, 83.25], [0.0, 199.0, 66.75], [0.0, 0.0, 1.0]])


def test_project_inverts_backproject():
    v, u = pixel_grid(13, 17)
    z = np.random.default_rng(0).uniform(5.0, 90.0, u.shape)
    p = backproject(u, v, z, *intrinsics_of(K))
    assert p.shape == (13, 17, 3)
    uu, vv = project(p[..., 0], p[..., 1], p[..., 2], *intrinsics_of(K))
    np.testing.assert_allclose(uu, u, atol=1e-9)
    np.testing.assert_allclose(vv, v, atol=1e-9)


def test_numpy_and_torch_agree_and_rays_times_depth_is_exact():
    v, u = pixel_grid(9, 11)
    z = np.random.default_rng(1).uniform(1.0, 50.0, u.shape).astype(np.float32)
    fx, fy, cx, cy = intrinsics_of(K)
    p_np = backproject(u.astype(np.float32), v.astype(np.float32), z, fx, fy, cx, cy)
    ut, vt, zt = (torch.from_numpy(a.astype(np.float32)) for a in (u, v, z))
    p_t = backproject(ut, vt, zt, fx, fy, cx, cy)
    assert isinstance(p_t, torch.Tensor) and p_t.dtype == torch.float32
    np.testing.assert_array_equal(p_t.numpy(), p_np)
    r = rays(ut, vt, fx, fy, cx, cy)
    assert torch.equal(r * zt.unsqueeze(-1), p_t)
    assert torch.all(r[..., 2] == 1)


def test_device_resolution():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device"):
            resolve_device("cuda")
        assert resolve_device("cuda:0", fall_back_to_cpu=True).type == "cpu"
    with pytest.raises(ConfigError, match="unknown device"):
        resolve_device("tpu7")
