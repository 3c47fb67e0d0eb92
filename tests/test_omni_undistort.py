import numpy as np
import pytest

from endomd_batch.data.omni import (
    C3VDV2_INTRINSICS,
    format_intrinsics,
    project,
    read_intrinsics,
    unproject,
)
from endomd_batch.data.undistort import build_remap, fit_pinhole, remap_depth
from endomd_batch.errors import InputError


def test_project_inverts_unproject_across_the_image():
    intr = C3VDV2_INTRINSICS
    vv, uu = np.mgrid[0:1080:9, 0:1350:9].astype(float)
    rays = unproject(intr, uu, vv)
    depth = np.random.default_rng(0).uniform(5, 95, uu.shape)
    pts = rays / rays[..., 2:3] * depth[..., None]
    u, v, ok = project(intr, pts)
    assert ok.all()
    assert np.abs(u - uu).max() < 1e-6 and np.abs(v - vv).max() < 1e-6


def test_scaled_intrinsics_see_the_same_rays():
    full, quarter = C3VDV2_INTRINSICS, C3VDV2_INTRINSICS.scaled(337, 270)
    # pixel-area convention: quarter-res pixel centre (u, v) ↔ full-res ((u+.5)/s − .5, …)
    s = quarter.width / full.width
    u, v = np.array([3.0, 100.0, 200.0]), np.array([5.0, 130.0, 260.0])
    r_q = unproject(quarter, u, v)
    r_f = unproject(full, (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5)
    cos = (r_q * r_f).sum(-1) / np.linalg.norm(r_q, axis=-1) / np.linalg.norm(r_f, axis=-1)
    assert np.all(cos > 1 - 1e-9)


def test_intrinsics_file_round_trip_and_errors(tmp_path):
    p = tmp_path / "camera_intrinsics.txt"
    p.write_text(format_intrinsics(C3VDV2_INTRINSICS))
    assert read_intrinsics(p) == C3VDV2_INTRINSICS
    p.write_text("; omni\nwidth = 1350\nheight = abc\n")
    with pytest.raises(InputError, match="height is not a number"):
        read_intrinsics(p)


def test_pinhole_view_stays_inside_the_source_and_is_widest():
    intr = C3VDV2_INTRINSICS
    pin = fit_pinhole(intr, 675, 540, margin_px=1.0)
    t = build_remap(intr, pin)
    assert t.inside.all()
    # a 1 % wider view leaves the source image at the border
    wider = type(pin)(675, 540, pin.fx * 0.99, pin.fy * 0.99, pin.cx, pin.cy)
    assert not build_remap(intr, wider).inside.all()


def test_depth_remap_does_not_blend_across_edges():
    intr = C3VDV2_INTRINSICS.scaled(160, 128)
    pin = fit_pinhole(intr, 80, 64)
    t = build_remap(intr, pin)
    code = np.full((128, 160), 13107, np.uint16)  # 20 mm at 100/65535 mm per code
    code[:, 80:] = 39321  # a depth step to 60 mm
    out, ok = remap_depth(code, t, edge_rel_tol=0.02, mm_per_code=100 / 65535)
    assert ok.all()
    vals = np.unique(np.round(out[ok], 3))
    assert set(vals) == {20.0, 60.0}  # no in-between values at the step
