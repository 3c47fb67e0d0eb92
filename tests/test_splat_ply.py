"""3DGS PLY: layout, exact round trip, plyfile and open3d read it, non-finite rows dropped."""

import math

import numpy as np
import pytest
import torch
from plyfile import PlyData

from endomd_batch.errors import InputError
from endomd_batch.splat import FieldSettings, GaussianField, Gaussians, read_ply, write_ply
from endomd_batch.splat.ply import COLUMNS, SH_C0


def _gaussians(n, isotropic, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g) * 30,
        log_scales=torch.randn(n, 1 if isotropic else 3, generator=g),
        logit_opacities=torch.randn(n, generator=g) * 3,
        colors=torch.rand(n, 3, generator=g),
        quats=None if isotropic else torch.randn(n, 4, generator=g),
    )


def test_layout_and_values_as_3dgs(tmp_path):
    g = _gaussians(5, isotropic=False)
    path = tmp_path / "static_gaussians.ply"
    assert write_ply(path, g) == 5
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    assert [p.name for p in v.properties] == list(COLUMNS)
    assert all(v.data.dtype[c] == np.dtype("<f4") for c in COLUMNS)
    assert not ply.text
    np.testing.assert_array_equal(v["opacity"], g.logit_opacities.numpy())
    np.testing.assert_array_equal(v["scale_1"], g.log_scales[:, 1].numpy())
    np.testing.assert_array_equal(v["rot_0"], g.quats[:, 0].numpy())
    np.testing.assert_allclose(v["f_dc_2"], (g.colors[:, 2].double().numpy() - 0.5) / SH_C0,
                               rtol=1e-6)
    np.testing.assert_array_equal(v["nx"], np.zeros(5, np.float32))


@pytest.mark.parametrize("isotropic", [True, False])
def test_round_trip(tmp_path, isotropic):
    g = _gaussians(50, isotropic)
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    write_ply(a, g)
    back = read_ply(a, isotropic=isotropic)
    for name in ("means", "log_scales", "logit_opacities", "quats"):
        x, y = getattr(g, name), getattr(back, name)
        assert (x is None) == (y is None)
        if x is not None:
            assert torch.equal(x, y), name
    torch.testing.assert_close(back.colors, g.colors, atol=2e-7, rtol=0)  # via f_dc
    write_ply(b, back)
    assert a.read_bytes() == b.read_bytes()  # read -> write reproduces the file exactly


def test_isotropic_fields_write_three_equal_scales_and_identity_rotation(tmp_path):
    g = _gaussians(4, isotropic=True)
    field = GaussianField.from_tensors(g.means, g.log_scales, g.logit_opacities, g.colors,
                                       settings=FieldSettings(isotropic=True))
    write_ply(tmp_path / "f.ply", field)
    v = PlyData.read(str(tmp_path / "f.ply"))["vertex"]
    np.testing.assert_array_equal(v["scale_0"], v["scale_2"])
    np.testing.assert_array_equal(v["rot_0"], np.ones(4, np.float32))
    assert np.all(v["rot_3"] == 0)
    aniso = read_ply(tmp_path / "f.ply")
    assert aniso.log_scales.shape == (4, 3) and aniso.quats.shape == (4, 4)


def test_non_finite_rows_are_dropped_with_a_warning(tmp_path):
    g = _gaussians(6, isotropic=False)
    g.means[1, 0] = math.nan
    g.logit_opacities[4] = math.inf
    g.colors[5, 2] = -math.inf
    with pytest.warns(RuntimeWarning, match="3 of 6"):
        assert write_ply(tmp_path / "x.ply", g) == 3
    back = read_ply(tmp_path / "x.ply")
    assert torch.equal(back.means, g.means[[0, 2, 3]])


def test_open3d_reads_the_points(tmp_path):
    o3d = pytest.importorskip("open3d")
    g = _gaussians(20, isotropic=True)
    write_ply(tmp_path / "g.ply", g)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "g.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), g.means.numpy(), rtol=0, atol=1e-5)


def test_unreadable_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_ply(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply")
    with pytest.raises(InputError, match="PLY"):
        read_ply(tmp_path / "junk.ply")
    from plyfile import PlyElement

    pts = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(pts, "vertex")]).write(str(tmp_path / "points.ply"))
    with pytest.raises(InputError, match="missing properties"):
        read_ply(tmp_path / "points.ply")
