"""geometry/pinhole.py: projection inverts back-projection, numpy and torch agree bit for bit,
and back-projection equals rays × depth exactly (what lets every caller share it)."""

import numpy as np
import pytest
import torch

from endomd_batch.device import resolve_device
from endomd_batch.errors import ConfigError
from endomd_batch.geometry.camera import Camera
from endomd_batch.geometry.pinhole import (
    backproject,
    intrinsics_entries,
    pixel_grid,
    project,
    project_inverse_depth,
    ray_xy,
    rays,
)

K = np.array([[210.5, 0.0, 83.25], [0.0, 199.0, 66.75], [0.0, 0.0, 1.0]])


def test_project_inverts_backproject():
    v, u = pixel_grid(13, 17)
    z = np.random.default_rng(0).uniform(5.0, 90.0, u.shape)
    p = backproject(u, v, z, *map(float, intrinsics_entries(K)))
    assert p.shape == (13, 17, 3)
    uu, vv = project(p[..., 0], p[..., 1], p[..., 2], *map(float, intrinsics_entries(K)))
    np.testing.assert_allclose(uu, u, atol=1e-9)
    np.testing.assert_allclose(vv, v, atol=1e-9)


def test_numpy_and_torch_agree_and_rays_times_depth_is_exact():
    v, u = pixel_grid(9, 11)
    z = np.random.default_rng(1).uniform(1.0, 50.0, u.shape).astype(np.float32)
    fx, fy, cx, cy = map(float, intrinsics_entries(K))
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


def test_intrinsics_entries_keep_float32_pixels_in_float64():
    # the tracker lifts the matcher's float32 pixel coordinates with a float64 K: K's own
    # scalars promote them to float64, Python floats would leave them float32
    uv = np.array([[10.25, 20.5], [30.75, 1.125]], np.float32)
    z = np.array([12.3, 45.6])
    kept = backproject(uv[:, 0], uv[:, 1], np.float32(z), *intrinsics_entries(K))
    adapted = backproject(uv[:, 0], uv[:, 1], np.float32(z), *map(float, intrinsics_entries(K)))
    assert kept.dtype == np.float64 and adapted.dtype == np.float32
    np.testing.assert_array_equal(kept[:, 0], (uv[:, 0].astype(np.float64) - K[0, 2]) / K[0, 0]
                                  * np.float32(z))


def test_ray_xy_broadcasts_and_matches_rays():
    u = np.arange(5, dtype=np.float32)[None, :]
    v = np.arange(4, dtype=np.float32)[:, None]
    fx, fy, cx, cy = (np.float32(k) for k in map(float, intrinsics_entries(K)))
    x, y = ray_xy(u, v, fx, fy, cx, cy)
    assert x.shape == (1, 5) and y.shape == (4, 1) and x.dtype == np.float32
    vv, uu = (g.astype(np.float32) for g in pixel_grid(4, 5))
    r = rays(uu, vv, fx, fy, cx, cy)
    np.testing.assert_array_equal(r[..., 0], np.broadcast_to(x, (4, 5)))
    np.testing.assert_array_equal(r[..., 1], np.broadcast_to(y, (4, 5)))


def test_project_inverse_depth_agrees_with_project():
    p = backproject(*pixel_grid(6, 7)[::-1], np.full((6, 7), 20.0), *map(float, intrinsics_entries(K)))
    a = project(p[..., 0], p[..., 1], p[..., 2], *map(float, intrinsics_entries(K)))
    b = project_inverse_depth(p[..., 0], p[..., 1], 1.0 / p[..., 2], *map(float, intrinsics_entries(K)))
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_one_intrinsics_type():
    from endomd_batch.data.omni import C3VDV2_INTRINSICS
    from endomd_batch.data.undistort import fit_pinhole
    from endomd_batch.splat import Camera as SplatCamera

    cam = fit_pinhole(C3VDV2_INTRINSICS.scaled(337, 270), 168, 134)
    assert isinstance(cam, Camera) and SplatCamera is Camera
    assert cam.matrix.dtype == np.float64
    np.testing.assert_array_equal(cam.matrix, cam.K(torch.float64).numpy())
    assert Camera.from_K(cam.matrix, cam.width, cam.height) == cam
