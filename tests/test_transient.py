"""The transient field (Eq. 6–10): initialisation, separation objective, recycling, transient-only
fitting, carrying between frames, the EXR masks, and a debris blob on a tiny moving scene."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from endomd_batch.config import load_config
from endomd_batch.data.framestore import Frame
from endomd_batch.export.exr import read_alpha_exr, write_alpha_exr
from endomd_batch.matching.dis import DISMatcher
from endomd_batch.slam.mapper import MapperSettings, MapView, StaticMapper, mapping_loss
from endomd_batch.slam.system import SlamSystem
from endomd_batch.slam.tracker import MIN_TRANSIENT_WEIGHT, transient_weights
from endomd_batch.slam.transient import (
    TransientRecycling,
    TransientSet,
    activity,
    carry_transient_set,
    init_transient_set,
    recycle,
)
from endomd_batch.splat import Camera, composite, render

W, H, F = 80, 64, 64.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
PLANE_Z = 40.0
STEP_MM = 0.6  # lateral camera motion per frame (≈ 1 px)


def _cfg(*extra: str):
    return load_config(None, ["device=cpu", "render.backend=torch", "mapping.iterations=6",
                              "decomposition.transient_per_frame=120", *extra])


def plane_frame(i: int, blob: bool) -> Frame:
    """Frame i of a textured fronto-parallel plane seen by a camera moving along +x; optionally an
    opaque green disc fixed on the lens (image centre-left, radius 11 px)."""
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    xw = (uu - K[0, 2]) / F * PLANE_Z + STEP_MM * i
    yw = (vv - K[1, 2]) / F * PLANE_Z
    rgb = np.stack([150 + 80 * np.sin(xw * 0.35) * np.cos(yw * 0.3),
                    90 + 50 * np.sin(yw * 0.45 + 1.0),
                    80 + 60 * np.cos(xw * 0.25 - yw * 0.2)], -1)
    if blob:
        disc = blob_mask()
        rgb[disc] = (20, 200, 40)
    depth = np.full((H, W), PLANE_Z, np.float32)
    return Frame(i, i, rgb.clip(0, 255).astype(np.uint8), depth, np.ones((H, W), bool))


def blob_mask() -> np.ndarray:
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    return (uu - 28) ** 2 + (vv - 30) ** 2 < 11**2


def pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = STEP_MM * i
    return T


def view(i: int, blob: bool = False) -> MapView:
    f = plane_frame(i, blob)
    return MapView.from_numpy(f.rgb, f.depth, f.valid, pose(i), torch.device("cpu"), i)


@pytest.fixture
def camera() -> Camera:
    return Camera.from_K(K, W, H)


def _mapper(cfg, camera) -> StaticMapper:
    """A mapper built as the SLAM builds it: handed only the sections it reads."""
    return StaticMapper(MapperSettings.from_config(cfg), camera, torch.device("cpu"),
                        np.random.default_rng(0))


def _loss(out, view, cfg):
    return mapping_loss(out, view, cfg.mapping, cfg.decomposition)


def test_initialisation_backprojects_valid_pixels_onto_the_surface(camera, one_torch_thread):
    cfg = _cfg()
    v = view(3)
    v.valid[:, :10] = False  # a blind band: no transient may start there
    ts = init_transient_set(3, v.rgb, v.depth, v.valid, camera, v.world_to_camera,
                            cfg.decomposition, np.random.default_rng(0))
    assert len(ts.field) == cfg.decomposition.transient_per_frame
    means = ts.field.means.detach().double()
    cam = means @ v.world_to_camera[:3, :3].double().T + v.world_to_camera[:3, 3].double()
    assert torch.allclose(cam[:, 2], torch.full_like(cam[:, 2], PLANE_Z), atol=1e-4)
    u = cam[:, 0] / cam[:, 2] * F + K[0, 2]
    assert float(u.min()) >= 10 - 1e-3  # only valid pixels were sampled
    assert torch.allclose(ts.field.opacities().detach(), torch.full((len(ts.field),), 0.05), atol=1e-6)
    # colours are the frame's at the sampled pixels
    px = torch.round(u).long(), torch.round(cam[:, 1] / cam[:, 2] * F + K[1, 2]).long()
    assert torch.allclose(ts.field.colors, v.rgb[px[1], px[0]], atol=1e-6)


def test_composite_is_eq6_and_the_loss_has_the_separation_terms(camera, one_torch_thread):
    cfg = _cfg()
    mapper = _mapper(cfg, camera)
    v = view(0)
    mapper.map_frame(v, [])
    ts = mapper.transients[0]
    out = render([mapper.field, ts.field], camera, [v.world_to_camera, ts.world_to_camera],
                 cfg.render)
    assert torch.allclose(out.rgb, composite(out.static_rgb, out.transient.rgb,
                                               out.transient.alpha), atol=1e-6)
    base = _cfg("decomposition.w_transient=0", "decomposition.w_background=0")
    m = v.valid
    extra = float((_loss(out, v, cfg) - _loss(out, v, base)).detach())
    d = cfg.decomposition
    want = d.w_transient * float(out.transient.alpha[m].mean().detach()) + d.w_background * float(
        (1 - out.alpha[m]).mean().detach())
    assert extra == pytest.approx(want, rel=1e-4)


def test_separation_gradients_push_transient_alpha_down_and_static_alpha_up(camera,
                                                                           one_torch_thread):
    """Where the static field already explains the frame, only Eq. 7–8's separation terms act:
    descent lowers every transient opacity and raises the static ones."""
    cfg = _cfg("mapping.lambda_rgb=0", "mapping.lambda_depth=0")
    mapper = _mapper(cfg, camera)
    v = view(0)
    mapper.map_frame(v, [])
    ts = mapper.transients[0]
    mapper.field.zero_grad()
    ts.field.zero_grad()
    out = render([mapper.field, ts.field], camera, [v.world_to_camera, ts.world_to_camera],
                 cfg.render)
    _loss(out, v, cfg).backward()
    g_t = ts.field.params["logit_opacities"].grad
    g_s = mapper.field.params["logit_opacities"].grad
    visible_t = g_t != 0
    assert visible_t.float().mean() > 0.9
    assert bool((g_t[visible_t] > 0).all())  # gradient descent lowers α^t
    visible_s = g_s != 0
    assert visible_s.float().mean() > 0.5
    assert bool((g_s[visible_s] < 0).all())  # and raises α^s


def test_recycling_keeps_the_count_and_the_optimizer_state_aligned(camera, one_torch_thread):
    cfg = _cfg()
    d = cfg.decomposition
    rng = np.random.default_rng(1)
    v = view(0)
    ts = init_transient_set(0, v.rgb, v.depth, v.valid, camera, v.world_to_camera, d, rng)
    # one Adam step so that every row has moments, then silence a third of the slots
    ts.field.zero_grad()
    r = ts.render(camera, cfg.render)
    r.rgb.sum().backward()
    ts.field.step()
    dead = torch.arange(0, len(ts.field), 3)
    with torch.no_grad():
        ts.field.params["logit_opacities"][dead] = -30.0
    a = activity(ts, camera, cfg.render)
    assert bool((a[dead] < d.activity_min_px).all())
    state = ts.field.optimizer.state
    before = {k: state[p]["exp_avg"].clone() for k, p in ts.field.params.items()}
    residual = torch.zeros(H, W)
    residual[40:50, 50:60] = 1.0  # re-sampled slots must land here
    n = recycle(ts, camera, v.rgb, v.depth, v.valid, residual, d, cfg.render, rng)
    inactive = a < d.activity_min_px
    assert n == int(inactive.sum()) > 0
    assert len(ts.field) == d.transient_per_frame
    for k, p in ts.field.params.items():
        mom = state[p]
        assert mom["exp_avg"].shape == p.shape and mom["exp_avg_sq"].shape == p.shape
        assert bool((mom["exp_avg"][inactive] == 0).all())  # recycled rows start afresh
        assert torch.equal(mom["exp_avg"][~inactive], before[k][~inactive])
    # the re-sampled half sits in the residual window, the duplicated half next to active ones
    cam = ts.field.means.detach()[inactive]
    u = cam[:, 0] / cam[:, 2] * F + K[0, 2]
    in_window = (u >= 49.5) & (u <= 60.5)
    assert int(in_window.sum()) >= n - round(d.recycle_duplicate_fraction * n)
    assert bool((activity(ts, camera, cfg.render)[inactive] > 0).all())


def test_recycling_strategy_recycles_on_the_sets_own_step_schedule(camera, one_torch_thread):
    """TransientRecycling.after_step: nothing (and no random draw) off the schedule; on it,
    exactly `recycle` with the composite's residual on valid pixels."""
    cfg = _cfg("decomposition.recycle_every_iterations=3")
    d = cfg.decomposition
    v = view(0)
    ts = init_transient_set(0, v.rgb, v.depth, v.valid, camera, v.world_to_camera, d,
                            np.random.default_rng(1))
    with torch.no_grad():
        ts.field.params["logit_opacities"][::4] = -30.0  # a quarter of the slots inactive
    twin = TransientSet.from_state_dict(ts.state_dict(), d)
    pred = v.rgb.flip(1)  # a composite that is wrong somewhere
    strategy = TransientRecycling(d, cfg.render)
    rng, rng_twin = np.random.default_rng(7), np.random.default_rng(7)
    ts.steps = 2
    assert strategy.after_step(ts, camera, v.rgb, v.depth, v.valid, pred, rng) == 0
    assert rng.random() == rng_twin.random()  # no draw was taken
    ts.steps = 3
    n = strategy.after_step(ts, camera, v.rgb, v.depth, v.valid, pred, rng)
    residual = torch.where(v.valid, (pred - v.rgb).abs().mean(-1), torch.zeros(H, W))
    assert n == recycle(twin, camera, v.rgb, v.depth, v.valid, residual, d, cfg.render,
                        rng_twin) > 0
    for name, p in ts.field.params.items():
        assert torch.equal(p, twin.field.params[name])


def test_carried_set_keeps_its_pixels_and_is_an_independent_copy(camera, one_torch_thread):
    cfg = _cfg()
    d = cfg.decomposition
    a, b = view(0), view(5)
    ts_a = init_transient_set(0, a.rgb, a.depth, a.valid, camera, a.world_to_camera, d,
                              np.random.default_rng(0))
    ts_b = carry_transient_set(ts_a, 5, b.world_to_camera, d)
    ra, rb = ts_a.render(camera, cfg.render), ts_b.render(camera, cfg.render)
    assert torch.allclose(ra.alpha, rb.alpha, atol=1e-5)  # camera-attached: same pixels
    assert torch.allclose(ra.rgb, rb.rgb, atol=1e-5)
    assert not torch.allclose(ts_a.field.means, ts_b.field.means)  # but other world points
    with torch.no_grad():
        ts_a.field.params["logit_opacities"].fill_(5.0)
    assert torch.allclose(ts_b.render(camera, cfg.render).alpha, rb.alpha)


def test_gate_closed_fits_only_the_transient_set(camera, one_torch_thread):
    cfg = _cfg()
    mapper = _mapper(cfg, camera)
    mapper.map_frame(view(0), [])
    frozen = {k: v.detach().clone() for k, v in mapper.field.params.items()}
    stats = mapper.fit_transient_only(view(1, blob=True))
    assert stats.iterations == cfg.mapping.iterations
    for k, v in mapper.field.params.items():
        assert torch.equal(v.detach(), frozen[k])
    tr = mapper.transient_render(1)
    disc = torch.from_numpy(blob_mask())
    assert float(tr.alpha[disc].mean()) > float(tr.alpha[~disc].mean()) + 0.2


def test_transient_weights_are_floored_for_a_fully_covered_frame():
    uv = np.array([[1.0, 1.0], [3.0, 2.0]])
    m = transient_weights(uv, np.ones((4, 5), np.float32), 2.0)
    assert np.all(m == MIN_TRANSIENT_WEIGHT)
    m = transient_weights(uv, np.zeros((4, 5), np.float32), 2.0)
    assert np.all(m == 1.0)


def test_exr_masks_round_trip_through_openexr_and_opencv(tmp_path):
    rng = np.random.default_rng(0)
    alpha = rng.random((33, 47)).astype(np.float32)
    path = tmp_path / "transient" / "0042.exr"
    write_alpha_exr(path, alpha)
    assert np.array_equal(read_alpha_exr(path), alpha)
    os.environ["OPENCV_IO_ENABLE_OPENEXR"] = "1"  # read at decode time by OpenCV's codec
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.float32 and np.array_equal(img, alpha)
    assert [p.name for p in path.parent.iterdir()] == ["0042.exr"]  # no temporary left behind
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(Exception, match="not a readable EXR"):
        read_alpha_exr(tmp_path / "bad.exr")


@pytest.mark.slow
@pytest.mark.parametrize("decomposition", [True, False])
def test_debris_blob_goes_to_the_transient_field_not_the_static_map(decomposition,
                                                                    one_torch_thread):
    """A large opaque blob on the lens from frame 4 on, the scene sliding under it: with the
    decomposition the transient alpha covers the blob and the static map under it keeps the
    plane's colours; without it the static map takes the blob's colour."""
    cfg = _cfg(f"decomposition.enabled={str(decomposition).lower()}", "memory.enabled=false",
               "mapping.iterations=10")
    frames_out = []
    system = SlamSystem(cfg, K, W, H, DISMatcher(), torch.device("cpu"),
                        on_transient=frames_out.append)
    n = 18
    for i in range(n):
        system.process(plane_frame(i, blob=i >= 4))
    res = system.result()
    disc = blob_mask()
    if decomposition:
        assert len(frames_out) == n
        ious = []
        for tf in frames_out[8:]:
            pred = tf.alpha > 0.5
            ious.append((pred & disc).sum() / (pred | disc).sum())
        assert np.mean(ious) >= 0.5
    else:
        assert frames_out == []
    # the static map rendered at the last pose, under the blob, against the clean plane
    w2c = torch.from_numpy(np.linalg.inv(res.poses[-1])).float()
    with torch.no_grad():
        static = render(res.mapper.field, Camera.from_K(K, W, H), w2c, cfg.render).static_rgb
    clean = plane_frame(n - 1, blob=False).rgb.astype(np.float32) / 255
    err = np.abs(static.numpy() - clean).mean(-1)[disc].mean()
    green = static.numpy()[disc][:, 1].mean() - static.numpy()[disc][:, 0].mean()
    if decomposition:
        assert err < 0.08
    else:
        assert green > 0.0  # the baseline paints the blob into the map


def test_occlusion_aware_static_keeps_covered_depth_out_of_the_static_field(camera,
                                                                            one_torch_thread):
    """decomposition.occlusion_aware_static: the depth under a covering transient is the
    artefact's, so it neither pulls the static depth nor seeds static Gaussians."""
    from endomd_batch.splat.render import FieldRender, RenderResult

    on = _cfg("decomposition.occlusion_aware_static=true")
    off = _cfg()
    v = view(0)
    h, w = v.depth.shape
    near = v.depth.clone()
    disc = torch.from_numpy(blob_mask())
    near[disc] = 2.0  # something on the lens
    v_near = MapView(v.rgb, near, v.valid, v.world_to_camera, 0)
    alpha_t = disc.float()
    tr = FieldRender(rgb=torch.zeros(h, w, 3), depth=torch.zeros(h, w), depth_sum=torch.zeros(h, w),
                     alpha=alpha_t, visible=torch.zeros(0, dtype=torch.bool))
    out = RenderResult(rgb=v.rgb, depth=v.depth, alpha=torch.ones(h, w), static_rgb=v.rgb,
                       static=tr, transient=tr)
    # static depth = the wall everywhere; the covered pixels' observation says 2 mm
    d_off = float(_loss(out, v_near, off)) - float(_loss(out, v, off))
    d_on = float(_loss(out, v_near, on)) - float(_loss(out, v, on))
    assert d_off == pytest.approx((PLANE_Z - 2.0) * float(disc.float().mean()), rel=1e-4)
    assert d_on == pytest.approx(0.0, abs=1e-6)

    # densification: a transient set that covers part of the view keeps static Gaussians out
    # of it (no mapping steps, so the new frame's set is rendered as densification saw it)
    on = _cfg("decomposition.occlusion_aware_static=true", "mapping.iterations=0")
    off = _cfg("mapping.iterations=0")
    mapper = _mapper(on, camera)
    mapper.map_frame(view(0), [])
    n0 = len(mapper.field)
    ts = mapper.last_transient
    with torch.no_grad():  # opaque on the left of the view, gone on the right
        x_cam = (ts.field.means @ ts.world_to_camera[:3, :3].T + ts.world_to_camera[:3, 3])[:, 0]
        ts.field.params["logit_opacities"].copy_(torch.where(x_cam < 0, 8.0, -20.0))
    assert 0.3 < float((ts.render(camera, on.render).alpha >= 0.5).float().mean()) < 0.7
    v1 = view(1)
    band = v1.depth.clone()
    band[20:44] = PLANE_Z - 10.0  # a nearer surface across the view: densify wants all of it
    far = MapView(v1.rgb, band, v1.valid, v1.world_to_camera, 1)
    stats = mapper.map_frame(far, [])
    with torch.no_grad():  # frame 1's set, carried from frame 0's α^t: the left of the view
        covered = mapper.transients[1].render(camera, on.render).alpha >= 0.5
    assert 0.2 < float(covered.float().mean()) < 0.8
    # only the pixels it leaves uncovered get static Gaussians
    new = mapper.field.means.detach()[n0:]
    pc = new @ far.world_to_camera[:3, :3].T + far.world_to_camera[:3, 3]
    u = (pc[:, 0] / pc[:, 2] * camera.fx + camera.cx).round().long().clamp(0, w - 1)
    v_px = (pc[:, 1] / pc[:, 2] * camera.fy + camera.cy).round().long().clamp(0, h - 1)
    assert stats.added > 0 and not bool(covered[v_px, u].any())
    plain = _mapper(off, camera)
    plain.map_frame(view(0), [])
    assert plain.map_frame(far, []).added > 1.5 * stats.added


@pytest.mark.parametrize("carry", [True, False])
def test_alpha_carry_starts_each_gaussian_at_the_previous_frames_alpha(carry, camera,
                                                                       one_torch_thread):
    """carry_as = alpha: frame t's set is drawn afresh (Eq. 9) and each Gaussian starts at the
    previous frame's α^t at its pixel, floored at the small initial opacity."""
    cfg = _cfg("mapping.iterations=0", f"decomposition.carry={str(carry).lower()}")
    d = cfg.decomposition
    assert d.carry_as == "alpha"
    mapper = _mapper(cfg, camera)
    mapper.map_frame(view(0), [])
    prev = mapper.last_transient
    with torch.no_grad():  # opaque on the left of the view, gone on the right
        x_cam = (prev.field.means @ prev.world_to_camera[:3, :3].T
                 + prev.world_to_camera[:3, 3])[:, 0]
        prev.field.params["logit_opacities"].copy_(torch.where(x_cam < 0, 8.0, -20.0))
        prior = prev.render(camera, cfg.render).alpha
    v1 = view(1)
    mapper.map_frame(v1, [])
    ts = mapper.transients[1]
    assert ts is not prev and len(ts.field) == d.transient_per_frame
    pc = ts.field.means.detach() @ ts.world_to_camera[:3, :3].T + ts.world_to_camera[:3, 3]
    assert torch.allclose(pc[:, 2], torch.full_like(pc[:, 2], PLANE_Z), atol=1e-3)  # Eq. 9
    u = (pc[:, 0] / pc[:, 2] * camera.fx + camera.cx).round().long()
    v = (pc[:, 1] / pc[:, 2] * camera.fy + camera.cy).round().long()
    got = ts.field.opacities().detach()
    if carry:
        want = prior[v, u].clamp(d.initial_opacity, 0.99)
        assert float(want.max()) > 0.9 and float(want.min()) == pytest.approx(d.initial_opacity)
    else:
        want = torch.full_like(got, d.initial_opacity)
    assert torch.allclose(got, want, atol=1e-5)
