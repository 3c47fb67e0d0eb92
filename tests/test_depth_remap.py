"""remap_depth and build_remap's tables against straightforward per-pixel references."""

import numpy as np
import pytest

from endomd_batch.data.c3vd import DEPTH_CODE_CLIPPED, depth_mm_per_code
from endomd_batch.data.omni import C3VDV2_INTRINSICS, project
from endomd_batch.data.undistort import build_remap, fit_pinhole, remap_depth
from endomd_batch.geometry import pinhole as pinhole_model
from endomd_batch.geometry.camera import Camera

TOL = 0.02
MM_PER_CODE = depth_mm_per_code(100.0)


def _code_to_mm(code):
    """The format's rule on its own (doc §3): z = code · 100 / 65535 mm; 0 (no surface hit,
    corner mask) and 65535 (clipped) are invalid, 0 mm."""
    z = code.astype(np.float64) * MM_PER_CODE
    z[code == DEPTH_CODE_CLIPPED] = 0.0
    return z


def _source_coords(intr, pin):
    """Every target pixel's ray projected into the source, pixel by pixel as the model says."""
    vv, uu = np.meshgrid(np.arange(pin.height, dtype=float), np.arange(pin.width, dtype=float),
                         indexing="ij")
    return project(intr, pinhole_model.rays(uu, vv, pin.fx, pin.fy, pin.cx, pin.cy))


def _reference(code, su, sv, inside):
    """remap_depth's rule, one pixel at a time in float64 from the mm image: bilinear where the
    4 neighbours are valid and within TOL of the smallest, else the nearest valid sample. Returns
    (depth, valid, blended, tie): `tie` marks blocks on the tolerance's boundary (float rounding
    decides them)."""
    z = _code_to_mm(code)
    H, W = code.shape
    out = np.zeros(su.shape)
    ok = np.zeros(su.shape, bool)
    tie = np.zeros(su.shape, bool)
    blended = np.zeros(su.shape, bool)
    for i, j in zip(*np.nonzero(inside)):
        x, y = su[i, j], sv[i, j]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
        block = np.array([z[y0, x0], z[y0, x1], z[y1, x0], z[y1, x1]])
        lo, hi = block.min(), block.max()
        tie[i, j] = lo > 0 and abs((hi - lo) - TOL * lo) < 1e-6 * lo
        if lo > 0 and hi - lo <= TOL * lo:
            ax, ay = x - x0, y - y0
            w = np.array([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay])
            out[i, j], ok[i, j], blended[i, j] = w @ block, True, True
        else:
            near = z[int(np.rint(y)), int(np.rint(x))]
            out[i, j], ok[i, j] = near, near > 0
    return out, ok, blended, tie


def _codes(shape, seed):
    """A smooth surface with a depth step, single-pixel holes and clipped codes, and a clipped
    patch: every branch of the rule occurs."""
    rng = np.random.default_rng(seed)
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    z = 30 + 3 * np.sin(xx / 15.0) + 2 * np.cos(yy / 9.0)
    z[:, int(0.55 * W):] += 30.0
    code = np.rint(z / 100 * 65535).astype(np.int64) + rng.integers(-40, 41, shape)
    code[rng.random(shape) < 0.04] = 0
    code[rng.random(shape) < 0.04] = 65535
    code[H // 3 : H // 3 + 9, W // 5 : W // 5 + 14] = 65535
    return code.astype(np.uint16)


@pytest.mark.parametrize("wider", [1.0, 0.6])  # 0.6: the view leaves the source at its border
def test_depth_remap_matches_a_per_pixel_reference(wider):
    intr = C3VDV2_INTRINSICS.scaled(160, 128)
    fit = fit_pinhole(intr, 80, 64, margin_px=0.0)
    pin = Camera(80, 64, fit.fx * wider, fit.fy * wider, fit.cx, fit.cy)
    valid_src = np.zeros((128, 160), bool)
    valid_src[4:-4, 6:-6] = True  # a corner mask's stand-in
    t = build_remap(intr, pin, valid_src)
    code = _codes((128, 160), seed=5)
    out, ok = remap_depth(code, t, TOL, MM_PER_CODE)
    su, sv, _ = _source_coords(intr, pin)
    ref, ref_ok, blended, tie = _reference(code, su, sv, t.inside)
    keep = ~tie
    assert out.dtype == np.float32 and ok.dtype == bool
    assert np.array_equal(ok[keep], ref_ok[keep])
    np.testing.assert_allclose(out[keep], ref[keep], rtol=2e-6, atol=0)
    assert np.all(out[~ok] == 0)
    assert not ok[~t.inside].any()
    # the data exercise every branch: blended, nearest kept, dropped
    n_inside = t.inside.sum()
    assert blended.sum() > 0.5 * n_inside
    assert (ref_ok & ~blended).sum() > 0.05 * n_inside
    assert (t.inside & ~ref_ok).sum() > 0.01 * n_inside
    if wider < 1:
        assert 0.2 < t.inside.mean() < 0.95


def test_remap_tables_project_every_pixel_like_the_model():
    """The tables' coordinates (computed on one quadrant and mirrored) are the projection of
    every pixel, for odd and even target sizes and for a pinhole off the image centre."""
    intr = C3VDV2_INTRINSICS.scaled(160, 128)
    for w, h, shift in ((80, 64, 0.0), (81, 63, 0.0), (80, 64, 3.25)):
        fit = fit_pinhole(intr, w, h)
        pin = Camera(w, h, fit.fx, fit.fy, fit.cx + shift, fit.cy)
        t = build_remap(intr, pin)
        su, sv, _ = _source_coords(intr, pin)
        assert t.inside.all()
        assert np.array_equal(t.rgb_map_x, (su * t.rgb_prescale).astype(np.float32))
        assert np.array_equal(t.rgb_map_y, (sv * t.rgb_prescale).astype(np.float32))
