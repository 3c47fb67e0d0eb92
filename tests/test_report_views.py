"""The report's building blocks on planted inputs: mesh thumbnails are pictures of that mesh, the
3D view's mesh is decimated with its colours kept and the ground truth lands in the map's frame,
and the lens timeline's coverage is the EXR masks' share at or above the threshold."""

import csv
import dataclasses

import cv2
import numpy as np
import OpenEXR
import pytest

from endomd_batch.config import load_config
from endomd_batch.evaluate.trajectory import ate
from endomd_batch.export.frames_csv import read_frames_csv
from endomd_batch.export.tum import write_tum
from endomd_batch.geometry.se3 import exp_so3, from_rt
from endomd_batch.report.lens import lens_timeline, top_coverage_frames
from endomd_batch.report.thumbnails import BACKGROUND, write_thumbnails
from endomd_batch.report.view3d import decimated_mesh, frustum_lines, gt_in_map_frame


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """4×4 pose from a rotation vector (first three) and a translation (last three)."""
    return from_rt(exp_so3(xi[:3]), xi[3:])


def _write_mesh(path, mesh):
    import open3d as o3d

    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def _foreground(png) -> np.ndarray:
    img = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    return img, np.any(np.abs(img.astype(int) - np.asarray(BACKGROUND)) > 3, axis=-1)


def _bbox_aspect(fg: np.ndarray) -> float:
    ys, xs = np.nonzero(fg)
    return (xs.max() - xs.min() + 1) / (ys.max() - ys.min() + 1)


def test_thumbnails_show_the_mesh_in_its_colours_from_fixed_views(tmp_path):
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=5.0, resolution=30)
    sphere.paint_uniform_color([0.9, 0.1, 0.1])
    # a green bar 40 mm long, tilted in the world: the views follow its own axes
    bar = o3d.geometry.TriangleMesh.create_box(40.0, 8.0, 6.0)
    bar.paint_uniform_color([0.1, 0.8, 0.2])
    bar.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0.4, -0.7, 1.1]), center=(0, 0, 0))
    bar.translate([100.0, -20.0, 55.0])
    shots = {}
    for name, mesh in (("sphere", sphere), ("bar", bar)):
        paths = write_thumbnails(_write_mesh(tmp_path / f"{name}.ply", mesh), tmp_path / name)
        assert [p.name for p in paths] == ["thumb_side.png", "thumb_top.png", "thumb_end.png"]
        shots[name] = [_foreground(p) for p in paths]
    for name, main in (("sphere", 0), ("bar", 1)):
        for img, fg in shots[name]:
            assert 0.05 < fg.mean() < 0.95  # the mesh fills the frame but not all of it
            col = img[fg].mean(0)
            assert col[main] > 2.0 * np.delete(col, main).max(), (name, col)  # its own colour
            assert np.all(img[~fg] == BACKGROUND)
    # side and top views run along the bar's length, the end view looks down it
    (_, side), (_, top), (_, end) = shots["bar"]
    assert _bbox_aspect(side) > 2.5 and _bbox_aspect(top) > 2.5
    assert 0.6 < _bbox_aspect(end) < 1.8
    assert 0.8 < _bbox_aspect(shots["sphere"][0][1]) < 1.25
    # shaded, not flat: the headlight term varies over the sphere
    img, fg = shots["sphere"][0]
    assert img[fg][:, 0].std() > 10


def test_a_view_interpolates_vertex_colours_the_right_way_round():
    """A square facing the camera, red on world +x, blue on −x: looking along +z with +y up, +x
    is on the image's left (right-handed), and colour blends across the middle."""
    from endomd_batch.report.thumbnails import MeshArrays, render_view

    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    c = np.array([[0, 0, 1], [1, 0, 0], [1, 0, 0], [0, 0, 1]], float)
    mesh = MeshArrays(v, np.array([[0, 1, 2], [0, 2, 3]]), c)
    img = render_view(mesh, np.array([0.0, 0, 1]), np.array([0.0, 1, 0]), 80, 60).astype(int)
    row = img[30]
    fg = np.flatnonzero(np.any(np.abs(row - np.asarray(BACKGROUND)) > 3, axis=-1))
    left, right, mid = row[fg[2]], row[fg[-3]], row[(fg[0] + fg[-1]) // 2]
    assert left[0] > 200 and left[2] < 30  # red (+x) on the left
    assert right[2] > 200 and right[0] < 30
    assert 80 < mid[0] < 180 and 80 < mid[2] < 180  # interpolated, not nearest-vertex
    # every hit pixel is the barycentric blend: its red share grows linearly from left to right
    fgs = np.any(np.abs(img - np.asarray(BACKGROUND)) > 3, axis=-1)
    ys, xs = np.nonzero(fgs)
    red = img[ys, xs, 0] / np.maximum(img[ys, xs, 0] + img[ys, xs, 2], 1)
    expected = 1 - (xs - xs.min()) / (xs.max() - xs.min())
    assert np.abs(red - expected).max() < 0.08


def test_a_mesh_over_the_budget_is_decimated_with_its_vertex_colours(tmp_path):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=10.0, resolution=200)
    v = np.asarray(mesh.vertices)
    colour = lambda p: np.clip(0.5 + p / 20.0, 0, 1)  # noqa: E731  colour varies with position
    mesh.vertex_colors = o3d.utility.Vector3dVector(colour(v))
    n_in = len(mesh.triangles)
    assert n_in > 60_000
    (dv, dt, dc), n = decimated_mesh(_write_mesh(tmp_path / "big.ply", mesh), 60_000)
    assert n == n_in and 0 < len(dt) <= 60_000
    assert dt.max() < len(dv) and len(dc) == len(dv)
    assert np.abs(dc - colour(dv)).max() < 0.03  # colours still follow the surface
    # far over the budget: vertex clustering first, then the quadric; colours still kept
    (sv, st, sc), _ = decimated_mesh(tmp_path / "big.ply", 5_000)
    assert 2_500 < len(st) <= 5_000 and len(sv) < len(dv)
    assert np.abs(sc - colour(sv)).max() < 0.05
    assert np.abs(np.linalg.norm(sv, axis=1) - 10.0).max() < 0.3  # still the sphere


def test_ground_truth_is_brought_into_the_maps_frame(tmp_path):
    rng = np.random.default_rng(3)
    n = 12
    est = np.stack([exp_se3(np.r_[rng.normal(0, 0.05, 3), [0.5 * i, 0.1 * i, 2.0 * i]])
                    for i in range(n)])
    T = exp_se3(np.array([0.3, -0.2, 0.5, 4.0, -7.0, 11.0]))  # gt = T · est
    gt = T @ est
    write_tum(tmp_path / "trajectory_gt.txt", np.arange(n, dtype=float), gt)
    ts = np.arange(n, dtype=float)
    metrics = {"trajectory": {"alignment_gt_from_est": ate(est, gt).alignment.tolist()}}
    for m in (metrics, {}):  # from metrics.json, or computed when the metrics lack it
        got = gt_in_map_frame(tmp_path, m, ts, est)
        assert np.abs(got - est[:, :3, 3]).max() < 1e-6


def test_frusta_open_along_the_optical_axis():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    T = exp_se3(np.array([0.2, 0.4, -0.1, 5.0, 6.0, 7.0]))
    pts = frustum_lines([T], K, 80, 60, depth=3.0)
    far = pts[[1, 4, 7, 10]]  # apex, corner, gap, ...: the four corner points
    c, z = T[:3, 3], T[:3, 2]
    assert np.allclose(pts[0], c)
    assert np.allclose((far - c) @ z, 3.0)  # on the plane `depth` along the camera's z
    assert np.allclose(np.linalg.norm(far[0] - far[1]), 3.0 * 80 / 100)  # image width at depth


def _write_exr(path, y, lens=None):
    ch = {"Y": y.astype(np.float32)}
    if lens is not None:
        ch["lens"] = lens.astype(np.float32)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION,
                       "type": OpenEXR.scanlineimage}, ch) as f:
        f.write(str(path))


@pytest.fixture
def mask_run(tmp_path):
    """A run folder with frames.csv and planted masks: frame 3 has none; 5 and 7 a lens channel."""
    rng = np.random.default_rng(0)
    (tmp_path / "transient").mkdir()
    frames = [0, 1, 2, 3, 5, 7, 8, 9]
    masks = {}
    for f in frames:
        if f == 3:
            continue
        y = rng.uniform(0, 1, (30, 40)) ** (1 + f)  # coverage falls with the frame index
        y[0, :4] = 0.5  # exactly the threshold counts (as in the evaluation's IoU)
        lens = rng.uniform(0, 1, (30, 40)) if f in (5, 7) else None
        _write_exr(tmp_path / "transient" / f"{f:04d}.exr", y, lens)
        masks[f] = (y, lens)
    cols = ["frame", "gate", "rho", "n_valid", "relocalized", "keyframe", "track_ms", "map_ms",
            "n_static", "path", "mapped", "transient_fraction"]
    with open(tmp_path / "frames.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for f in frames:
            w.writerow([f, int(f not in (5, 7)), 0.1 if f in (5, 7) else 0.8, 100, 0, 0, 1, 1,
                        10, "tracked", 1, 0.0])
    return tmp_path, read_frames_csv(tmp_path / "frames.csv"), masks


def test_lens_timeline_coverage_is_the_masks_share_at_or_above_the_threshold(mask_run):
    out, rows, masks = mask_run
    cfg = load_config(None)
    labels = {f: {"flush": float(f in (5, 7, 8))} for f in range(10)}
    tl = lens_timeline(out, rows, cfg, labels)
    assert tl.frames.tolist() == [0, 1, 2, 3, 5, 7, 8, 9]
    for k, f in enumerate(tl.frames.tolist()):
        if f == 3:
            assert np.isnan(tl.coverage[k])  # no mask: a gap, not 0 %
            continue
        y, lens = masks[f]
        assert tl.coverage[k] == pytest.approx(np.mean(y >= 0.5), abs=1e-12)
        if lens is not None:
            assert tl.lens[k] == pytest.approx(np.mean(lens >= 0.5), abs=1e-12)
        else:
            assert np.isnan(tl.lens[k])
    assert tl.tau == cfg.gate.min_match_fraction and tl.lens_fraction is None
    assert tl.closed_intervals() == [(4.5, 7.5)]  # frames 5 and 7 are consecutive processed
    assert tl.flush_intervals() == [(4.5, 8.5)]
    # the CSV holds the same numbers
    back = list(csv.DictReader(tl.to_csv().splitlines()))
    assert [float(r["mask_coverage"]) for r in back if r["mask_coverage"]] == pytest.approx(
        [c for c in tl.coverage if np.isfinite(c)], abs=1e-6)
    # the strip picks the most covered frames, spaced, in time order
    assert top_coverage_frames(tl, 2) == [0, 5]  # 4 processed frames apart; frame 3 has none
    assert top_coverage_frames(tl, 3) == [0, 2, 5]  # indices 0, 2, 4: 8 // 3 = 2 apart
    # one event: 10 // 2 = 5 apart fits only one frame, so the spacing is halved to fit two
    burst = dataclasses.replace(tl, frames=np.arange(10), coverage=np.array(
        [0, 0, 0, 0, 0.9, 0.8, 0.7, 0, 0, 0.0]))
    assert top_coverage_frames(burst, 2) == [4, 6]
    assert top_coverage_frames(burst, 5) == [4, 5, 6]  # frames without coverage never shown
    assert top_coverage_frames(tl, 8) == [0, 1, 2, 5, 7, 8, 9]
    assert top_coverage_frames(tl, 1) == [0]


def test_lens_timeline_without_lens_channel_or_labels(mask_run):
    out, rows, masks = mask_run
    for f in (5, 7):
        _write_exr(out / "transient" / f"{f:04d}.exr", masks[f][0])
    rows = [dataclasses.replace(r, lens_fraction=0.25) for r in rows]  # lens evidence on
    tl = lens_timeline(out, rows, load_config(None), None)
    assert tl.lens is None and tl.flush is None and tl.flush_intervals() == []
    assert tl.lens_fraction.tolist() == [0.25] * len(rows)


def test_the_decimation_note_follows_the_budget_the_mesh_was_decimated_to():
    from endomd_batch.report.view3d import decimation_method

    assert decimation_method(60_000, 60_000) is None
    assert decimation_method(60_001, 60_000) == "quadric decimation"
    assert decimation_method(240_001, 60_000).startswith("vertex clustering")
    # a smaller budget clusters first at its own 4×, not at the default budget's
    assert decimation_method(20_001, 5_000).startswith("vertex clustering")
