"""Lens evidence (slam/lens.py): image-fixed artefacts told from tissue that moves with the
rigid flow, on a textured plane seen by a translating camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from endomd_batch.checkpoint_codec import Restore
from endomd_batch.config import load_config
from endomd_batch.config.models import LensEvidenceSettings
from endomd_batch.data.framestore import Frame
from endomd_batch.export.exr import read_alpha_exr, read_exr_channels, write_alpha_exr
from endomd_batch.slam.lens import LensEvidence, patch_ncc, rigid_flow
from endomd_batch.slam.lens_mask import fill_rims
from endomd_batch.slam.mapper import MapView, StaticMapper
from endomd_batch.slam.provenance import record_provenance
from endomd_batch.splat import Camera

W, H, F, Z = 96, 80, 70.0, 50.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
BLOB = (30, 60, 9)  # v, u, radius (px): a debris blob fixed on the lens


def _noise(seed: int, shape: tuple[int, int], sigma: float) -> np.ndarray:
    n = np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma)
    return (n - n.min()) / (n.max() - n.min())


TISSUE = _noise(1, (400, 600), 1.5)  # texture on the plane, 1 texel = 0.2 mm
DEBRIS = _noise(2, (H, W), 1.2)


def _pose(x_mm: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x_mm
    return T


def _frame(x_mm: float, blob: bool, gain: float = 1.0) -> np.ndarray:
    """RGB of the plane z = Z seen from a camera at x = x_mm (looking down +z)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    X = (u - K[0, 2]) / F * Z + x_mm
    Y = (v - K[1, 2]) / F * Z
    tex = cv2.remap(TISSUE, (X / 0.2 + 200).astype(np.float32), (Y / 0.2 + 200).astype(np.float32),
                    cv2.INTER_LINEAR)
    img = 0.25 + 0.6 * tex
    if blob:
        vb, ub, r = BLOB
        disk = (u - ub) ** 2 + (v - vb) ** 2 <= r * r
        img = np.where(disk, 0.15 + 0.5 * DEBRIS, img)
    img = np.clip(img * gain, 0, 1)
    return np.repeat((img * 255).round().astype(np.uint8)[..., None], 3, -1)


def _disk(r_extra: int = 0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    vb, ub, r = BLOB
    return (u - ub) ** 2 + (v - vb) ** 2 <= (r + r_extra) ** 2


def _run(ev: LensEvidence, n: int, step_mm: float, blob=lambda t: True, gain=lambda t: 1.0,
         start: int = 0):
    depth = np.full((H, W), Z, np.float32)
    valid = np.ones((H, W), bool)
    maps = None
    for t in range(start, start + n):
        x = t * step_mm
        f = ev.frame(t, _frame(x, blob(t), gain(t)), depth, valid, _pose(x))
        maps = ev.update(t, f)
    return maps


def _settings(**kw) -> LensEvidenceSettings:
    return LensEvidenceSettings(enabled=True, **kw)


def test_image_fixed_blob_is_called_lens_and_moving_tissue_is_not():
    ev = LensEvidence(_settings(), K, W, H)
    maps = _run(ev, 9, 1.0)  # 1.4 px/frame: every gap of ≥ 2 frames sees ≥ 2.8 px of flow
    inner, outside = _disk(-3), ~_disk(4)
    assert np.mean(maps.lens[inner] >= 0.9) > 0.95  # after 8 frames
    assert np.mean(maps.lens[outside] <= ev.s.prior + 1e-6) > 0.99
    assert not maps.lens_mask[outside].any()


def test_static_camera_abstains():
    ev = LensEvidence(_settings(), K, W, H)
    maps = _run(ev, 17, 0.0)  # no flow: both hypotheses predict the same patch
    np.testing.assert_allclose(maps.lens, ev.s.prior, atol=1e-6)
    assert not maps.lens_mask.any()


def test_tissue_moving_with_rigid_flow_never_scores_as_lens():
    ev = LensEvidence(_settings(), K, W, H)
    for n in (4, 9, 17):
        maps = _run(LensEvidence(_settings(), K, W, H), n, 0.5, blob=lambda t: False)
        assert maps.lens.max() < 0.5, n
    maps = _run(ev, 17, 0.5, blob=lambda t: False)
    assert maps.lens.max() <= ev.s.prior + 1e-6  # evidence only ever pushes tissue down


@pytest.mark.parametrize("g", [0.7, 1.3])
def test_gain_changes_do_not_trigger(g):
    ev = LensEvidence(_settings(), K, W, H)
    # the scope's light changes the brightness of every other frame by ±30 %
    maps = _run(ev, 17, 0.5, blob=lambda t: False, gain=lambda t: g if t % 2 else 1.0)
    assert maps.lens.max() < 0.5
    assert not maps.lens_mask.any()


def test_evidence_decays_after_the_blob_is_washed_off():
    s = _settings()
    ev = LensEvidence(s, K, W, H)
    maps = _run(ev, 17, 0.5)
    assert maps.lens[_disk(-3)].mean() > 0.9
    # a flush: six gate-closed frames (no evidence), then the lens is clean
    for t in range(17, 23):
        maps = ev.update(t, None)
    lo = ev.lens_log_odds[_disk(-3)].mean()
    assert maps.lens[_disk(-3)].mean() < 0.9  # fading during the flush alone
    maps = _run(ev, 17, 0.5, blob=lambda t: False, start=23)
    assert ev.lens_log_odds[_disk(-3)].mean() < lo
    assert not maps.lens_mask.any()


def test_gate_closed_frames_add_no_evidence_and_are_not_history():
    ev = LensEvidence(_settings(), K, W, H)
    for t in range(10):
        ev.update(t, None)
    assert len(ev.history) == 0
    np.testing.assert_allclose(ev.lens_log_odds, np.log(ev.s.prior / (1 - ev.s.prior)),
                               atol=1e-5)


def test_patch_ncc_is_gain_and_offset_invariant():
    a = _noise(3, (40, 40), 1.0)
    ncc = patch_ncc(a, 1.3 * a + 0.2, 7, 1e-4)
    assert ncc[5:-5, 5:-5].min() > 0.99
    flat = patch_ncc(np.zeros_like(a), a, 7, 0.02)
    assert np.abs(flat).max() < 1e-3


def test_rigid_flow_of_a_lateral_translation():
    depth = np.full((H, W), Z, np.float32)
    # camera moved +1 mm in x: points appear 1 mm further left, i.e. were F/Z px right before
    mx, my, zp = rigid_flow(depth, K, np.linalg.inv(_pose(0.0)) @ _pose(1.0))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(mx - u, F * 1.0 / Z, atol=1e-4)
    np.testing.assert_allclose(my - v, 0.0, atol=1e-4)
    np.testing.assert_allclose(zp, Z, atol=1e-4)


def test_fill_rims_fills_closed_rings_only():
    m = np.zeros((40, 40), bool)
    cv2.circle(m.view(np.uint8), (20, 20), 8, 1, 2)
    filled = fill_rims(m, 400)
    assert filled[20, 20] and not m[20, 20]
    assert not fill_rims(m, 50)[20, 20]  # larger than the limit: tissue seen through a ring
    open_ring = m.copy()
    open_ring[12:29, 20:] = False
    assert not fill_rims(open_ring, 400)[20, 20]


def test_exr_channels_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    y, lens = rng.random((7, 9)).astype(np.float32), rng.random((7, 9)).astype(np.float32)
    write_alpha_exr(tmp_path / "a.exr", y, lens)
    ch = read_exr_channels(tmp_path / "a.exr")
    assert set(ch) == {"Y", "lens"}
    np.testing.assert_array_equal(ch["Y"], y)
    np.testing.assert_array_equal(ch["lens"], lens)
    np.testing.assert_array_equal(read_alpha_exr(tmp_path / "a.exr"), y)
    write_alpha_exr(tmp_path / "b.exr", y)
    assert set(read_exr_channels(tmp_path / "b.exr")) == {"Y"}


def test_state_dict_round_trip_continues_identically():
    s = _settings()
    a = LensEvidence(s, K, W, H)
    _run(a, 9, 0.5)
    frames = {t: Frame(t, t, _frame(t * 0.5, True), np.full((H, W), Z, np.float32),
                       np.ones((H, W), bool)) for t in range(9)}
    state = a.state_dict()
    b = LensEvidence(s, K, W, H)
    b.load_state_dict(state, Restore(frames.__getitem__, None))
    ma, mb = _run(a, 8, 0.5, start=9), _run(b, 8, 0.5, start=9)
    np.testing.assert_array_equal(ma.lens, mb.lens)
    np.testing.assert_array_equal(a.last_scene, b.last_scene)


def test_retroactive_clean_up_removes_only_what_came_from_the_blob():
    """The blob is densified into the map at first sight (frame 0); once the evidence calls it
    lens, the Gaussians that came from its pixels go and every other row stays bit-identical."""
    cfg = load_config(None, ["device=cpu", "densify.pixel_stride_px=2",
                             "render.light_cosine_exponent=0", "decomposition.enabled=false"])
    cam = Camera.from_K(K, W, H)
    mapper = StaticMapper(cfg, cam, torch.device("cpu"), np.random.default_rng(0))
    depth, valid = np.full((H, W), Z, np.float32), np.ones((H, W), bool)
    view = MapView.from_numpy(_frame(0.0, True), depth, valid, _pose(0.0), torch.device("cpu"), 0)
    from endomd_batch.splat.densify import densify_from_frame

    densify_from_frame(mapper.field, view.rgb, view.depth, cam, view.world_to_camera, cfg.densify)
    record_provenance(mapper.field, 0, view, cam)
    before = {k: p.detach().clone() for k, p in mapper.field.params.items()}
    prov = mapper.provenance.clone()
    ev = LensEvidence(_settings(), K, W, H)
    maps = _run(ev, 17, 0.5)
    removed = mapper.forget_lens_pixels(maps.lens_mask, ev.last_scene, 16, 32)
    pix = prov[:, 1].numpy()
    called = cv2.dilate(maps.lens_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # densified at frame 0 from a pixel called lens now and never confirmed as tissue since
    from_blob = (called & (ev.last_scene < 0)).reshape(-1)[pix]
    assert removed == int(from_blob.sum()) > 0
    inner = _disk(-2).reshape(-1)[pix]
    assert from_blob[inner].mean() > 0.9  # the blob's Gaussians go ...
    assert _disk(2).reshape(-1)[pix][from_blob].mean() > 0.95  # ... and hardly any other
    keep = torch.from_numpy(~from_blob)
    for k, p in mapper.field.params.items():
        torch.testing.assert_close(p.detach(), before[k][keep], rtol=0, atol=0)
    # outside the provisional window nothing is removed
    mapper2 = StaticMapper(cfg, cam, torch.device("cpu"), np.random.default_rng(0))
    densify_from_frame(mapper2.field, view.rgb, view.depth, cam, view.world_to_camera, cfg.densify)
    record_provenance(mapper2.field, 0, view, cam)
    assert mapper2.forget_lens_pixels(maps.lens_mask, ev.last_scene, 40, 32) == 0


def test_free_space_violation_distrusts_depth_read_off_the_lens():
    """A flat (textureless) blob whose depth reads 5 mm — the artefact's own depth — gives the NCC
    nothing to decide on, but earlier frames saw the plane at 50 mm through where that point
    would be: the pixel is not trusted. Clean depth on the same frames never violates."""
    s = _settings()
    ev, clean = LensEvidence(s, K, W, H), LensEvidence(s, K, W, H)
    valid = np.ones((H, W), bool)
    blob = _disk()
    for t in range(12):
        x = t * 0.5
        rgb = _frame(x, False)
        rgb[blob] = 120  # flat: no texture for the NCC
        depth = np.full((H, W), Z, np.float32)
        m_clean = clean.update(t, clean.frame(t, rgb, depth.copy(), valid, _pose(x)))
        depth[blob] = 5.0
        m = ev.update(t, ev.frame(t, rgb, depth, valid, _pose(x)))
    assert np.mean(m.untrusted[_disk(-3)] >= 0.5) > 0.9
    assert np.mean(m.untrusted[~_disk(4)] >= 0.5) < 0.01
    assert np.mean(m_clean.untrusted >= 0.5) < 0.01
    off = LensEvidence(_settings(free_space=False), K, W, H)
    for t in range(12):
        x = t * 0.5
        rgb = _frame(x, False)
        rgb[blob] = 120
        depth = np.full((H, W), Z, np.float32)
        depth[blob] = 5.0
        m_off = off.update(t, off.frame(t, rgb, depth, valid, _pose(x)))
    assert np.mean(m_off.untrusted[_disk(-3)] >= 0.5) < 0.1  # the NCC alone abstains there
