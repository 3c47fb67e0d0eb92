"""Synthetic degraded sequences: on-disk layout, geometry conventions, degradations, determinism."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import tifffile

from endomd_batch.data.omni import format_intrinsics, project, read_intrinsics, unproject
from endomd_batch.data.synth import SynthSpec, camera_for, generate_sequence
from endomd_batch.data.synth import generate as gen
from endomd_batch.data.synth.render import view_mask
from endomd_batch.data.synth.scene import build_scene
from endomd_batch.data.synth.writer import SUMMARY_COLUMNS
from endomd_batch.errors import InputError

# A small severe sequence: fast-changing lens contamination so 40 frames show it all.
SEVERE = dict(frames=40, seed=7, flush_count=2, flush_frames=5, drop_count=4, debris_count=2,
              drift=0.004, lifetime_frames=25.0)


def _spec(**kw) -> SynthSpec:
    return SynthSpec(**{"name": "seq", "width": 80, "height": 64, **SEVERE, **kw})


@pytest.fixture(scope="module")
def severe(tmp_path_factory):
    root = tmp_path_factory.mktemp("severe")
    spec = _spec(name="severe", width=160, height=128)
    return root, spec, generate_sequence(root, spec)


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """The same scene with every lens degradation on, and with all of them off."""
    root = tmp_path_factory.mktemp("twins")
    on = generate_sequence(root, _spec(name="on"))
    off = generate_sequence(root, _spec(name="off", drops=False, debris=False, flush_count=0))
    return root, on, off


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _grey(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _depth_mm(seq: Path, i: int) -> np.ndarray:
    return tifffile.imread(seq / "depth" / f"{i:04d}_depth.tiff").astype(np.float64) * (100 / 65535)


def _poses(seq: Path) -> np.ndarray:
    rows = [np.array(line.split(","), dtype=np.float64) for line in
            (seq / "pose.txt").read_text().splitlines()]
    return np.stack([r.reshape(4, 4).T for r in rows])  # column-major on disk


def _labels(gt: Path) -> list[dict[str, str]]:
    with open(gt / "labels.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_matches_c3vdv2(severe):
    root, spec, res = severe
    seq, gt = root / "severe", root / "groundtruth" / "severe"
    assert (res.sequence_dir, res.groundtruth_dir) == (seq, gt)
    n = spec.frames
    for sub, pattern in (("rgb", "{:04d}.png"), ("depth", "{:04d}_depth.tiff"),
                         ("occlusions", "{:04d}_occlusion.png")):
        assert sorted(p.name for p in (seq / sub).iterdir()) == [pattern.format(i) for i in range(n)]
    for sub in ("transient", "clean"):
        assert sorted(p.name for p in (gt / sub).iterdir()) == [f"{i:04d}.png" for i in range(n)]
    rgb = _grey(seq / "rgb" / "0000.png")
    assert rgb.shape == (128, 160, 3) and rgb.dtype == np.uint8
    with tifffile.TiffFile(seq / "depth" / "0000_depth.tiff") as tif:
        page = tif.pages[0]
        assert (len(tif.pages), page.shape, page.dtype, page.compression, len(page.dataoffsets)) == (
            1, (128, 160), np.uint16, 1, 1)
    occ = _grey(seq / "occlusions" / "0000_occlusion.png")
    assert occ.shape == (128, 160) and occ.dtype == np.uint8
    assert set(np.unique(_grey(gt / "transient" / "0005.png"))) <= {0, 255}
    lines = (seq / "pose.txt").read_text().splitlines()
    assert len(lines) == n and all(len(line.split(",")) == 16 for line in lines)
    assert (root / "camera_intrinsics.txt").read_text() == format_intrinsics(camera_for(spec))
    assert SynthSpec.from_yaml(gt / "spec.yaml") == spec
    assert list(_labels(gt)[0]) == ["frame", "flush", "drop_fraction", "debris_fraction"]
    mesh = o3d.io.read_triangle_mesh(str(gt / "mesh.ply"))
    assert len(mesh.triangles) > 10_000 and mesh.has_vertex_normals()
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no staging left


def test_summary_sheet_has_real_columns_and_upserts(twins, tmp_path):
    root, _, _ = twins
    with open(root / "C3VDv2_Data_Summary_Sheet_v1.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == SUMMARY_COLUMNS and "Video Number " in SUMMARY_COLUMNS
        rows = {r["Video Name"]: r for r in reader}
    assert set(rows) == {"on", "off"}
    assert rows["on"]["Tags"] == "water on lens; debris on lens; water jet"
    assert rows["off"]["Tags"] == "" and rows["on"]["Total Frames"] == "40"
    # regenerating a name replaces its row and its folders
    (tmp_path / "C3VDv2_Data_Summary_Sheet_v1.csv").write_bytes(
        (root / "C3VDv2_Data_Summary_Sheet_v1.csv").read_bytes())
    generate_sequence(tmp_path, _spec(name="off", frames=20, flush_count=0))
    generate_sequence(tmp_path, _spec(name="off", frames=15, flush_count=0))
    with open(tmp_path / "C3VDv2_Data_Summary_Sheet_v1.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["Video Name"] for r in rows] == ["on", "off"] and rows[1]["Total Frames"] == "15"
    assert rows[1]["Tags"] == "water on lens; debris on lens"
    assert len(list((tmp_path / "off" / "rgb").iterdir())) == 15
    assert len(list((tmp_path / "groundtruth" / "off" / "clean").iterdir())) == 15


def test_depth_reprojects_between_frames(severe):
    """Frame i's depth, back-projected with the omni camera and GT pose, lands on frame i+3's."""
    root, spec, _ = severe
    seq = root / "severe"
    intr = read_intrinsics(root / "camera_intrinsics.txt")
    poses = _poses(seq)
    vv, uu = np.mgrid[0:intr.height, 0:intr.width]
    rays = unproject(intr, uu, vv)
    medians = []
    for i in range(0, spec.frames - 3, 6):
        di, dj = _depth_mm(seq, i), _depth_mm(seq, i + 3)
        ok = (di > 0) & (di < 99.9)
        pts = rays[ok] * (di[ok] / rays[ok][:, 2])[:, None]
        world = pts @ poses[i][:3, :3].T + poses[i][:3, 3]
        w2c = np.linalg.inv(poses[i + 3])
        cam = world @ w2c[:3, :3].T + w2c[:3, 3]
        u, v, valid = project(intr, cam)
        inside = valid & (u >= 0) & (u < intr.width - 1) & (v >= 0) & (v < intr.height - 1)
        u, v, z = u[inside], v[inside], cam[inside, 2]
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        a, b = u - u0, v - v0
        nb = np.stack([dj[v0, u0], dj[v0, u0 + 1], dj[v0 + 1, u0], dj[v0 + 1, u0 + 1]])
        good = np.all((nb > 0) & (nb < 99.9), axis=0)
        zj = (1 - a) * (1 - b) * nb[0] + a * (1 - b) * nb[1] + (1 - a) * b * nb[2] + a * b * nb[3]
        assert good.sum() > 5000
        medians.append(np.median(np.abs(zj - z)[good]))
    assert max(medians) < 0.01  # mm; the requirement downstream is ≪ 0.1 mm


def test_depth_points_lie_on_the_mesh(severe):
    root, _, _ = severe
    seq, gt = root / "severe", root / "groundtruth" / "severe"
    intr = read_intrinsics(root / "camera_intrinsics.txt")
    pose = _poses(seq)[10]
    d = _depth_mm(seq, 10)
    ok = (d > 0) & (d < 99.9)
    vv, uu = np.nonzero(ok)
    rays = unproject(intr, uu, vv)
    world = (rays * (d[ok] / rays[:, 2])[:, None]) @ pose[:3, :3].T + pose[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
        o3d.io.read_triangle_mesh(str(gt / "mesh.ply"))))
    dist = scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
    assert np.median(dist) < 0.005 and np.percentile(dist, 99) < 0.05


def test_pose_is_column_major_camera_to_world_looking_along_travel(severe):
    root, _, _ = severe
    raw = np.array((root / "severe" / "pose.txt").read_text().splitlines()[5].split(","), float)
    assert np.allclose(raw[[3, 7, 11]], 0.0) and raw[15] == 1.0  # translation sits at 12-14
    poses = _poses(root / "severe")
    rot = poses[:, :3, :3]
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rot), 1.0)
    step = np.diff(poses[:, :3, 3], axis=0)
    along = np.einsum("ij,ij->i", rot[:-1, :, 2], step / np.linalg.norm(step, axis=1)[:, None])
    assert np.mean(along > 0.5) > 0.9  # +z points down the lumen, the way the camera moves


def test_corner_mask_is_black_with_zero_depth(severe):
    root, _, _ = severe
    seq = root / "severe"
    view = view_mask(160, 128)
    assert 0.06 < np.mean(~view) < 0.08
    assert not view[0, 0] and not view[-1, -1] and view[64, 0] and view[0, 80]  # octagon
    for i in (1, 20):
        assert not _rgb(seq / "rgb" / f"{i:04d}.png")[~view].any()
        assert not _grey(seq / "depth" / f"{i:04d}_depth.tiff")[~view].any()
        assert not _rgb(root / "groundtruth" / "severe" / "clean" / f"{i:04d}.png")[~view].any()
    assert np.mean(_grey(seq / "depth" / "0001_depth.tiff")[view] > 0) > 0.95


def test_speed_statistics_are_c3vd_like():
    spec = SynthSpec(name="speed", frames=900, seed=3, width=80, height=64)
    poses = build_scene(spec).poses
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.17 < np.median(speed) < 0.23
    assert speed.max() <= 0.7 + 1e-6 and np.percentile(speed, 99) > 0.4
    rel = np.einsum("nij,nik->njk", poses[:-1, :3, :3], poses[1:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.median(angle) < 0.6 and angle.max() < 2.0  # degrees per frame


def test_flush_travel_sets_the_blind_distance():
    spec = SynthSpec(name="travel", frames=120, seed=5, flush_count=2, flush_frames=15,
                     flush_travel_mm=6.0, width=80, height=64)
    scene = build_scene(spec)
    speed = np.linalg.norm(np.diff(scene.poses[:, :3, 3], axis=0), axis=1)
    for start, stop in scene.flushes:
        assert speed[start - 1:stop].sum() == pytest.approx(6.0, abs=0.05)


def test_degradations_off_give_the_clean_frames(twins):
    root, on, off = twins
    for i in range(off.frames):
        name = f"{i:04d}.png"
        assert (root / "off" / "rgb" / name).read_bytes() == \
            (root / "groundtruth" / "off" / "clean" / name).read_bytes()
        assert not _grey(root / "groundtruth" / "off" / "transient" / name).any()
        # same scene and camera with degradations on: identical clean frames and depth
        assert (root / "groundtruth" / "on" / "clean" / name).read_bytes() == \
            (root / "groundtruth" / "off" / "clean" / name).read_bytes()
        assert (root / "on" / "depth" / f"{i:04d}_depth.tiff").read_bytes() == \
            (root / "off" / "depth" / f"{i:04d}_depth.tiff").read_bytes()
    assert (root / "on" / "pose.txt").read_bytes() == (root / "off" / "pose.txt").read_bytes()
    assert all(r["flush"] == "0" and float(r["drop_fraction"]) == 0 for r in
               _labels(root / "groundtruth" / "off"))


def test_transient_mask_covers_exactly_where_the_lens_changes_the_image(severe):
    root, spec, res = severe
    seq, gt = root / "severe", root / "groundtruth" / "severe"
    flushed = {i for a, b in res.flush_intervals for i in range(a, b)}
    covered = 0
    for i in range(spec.frames):
        if i in flushed:
            continue
        rgb = _rgb(seq / "rgb" / f"{i:04d}.png").astype(int)
        clean = _rgb(gt / "clean" / f"{i:04d}.png").astype(int)
        mask = _grey(gt / "transient" / f"{i:04d}.png") > 0
        changed = np.abs(rgb - clean).max(axis=2) > 0
        assert not (changed & ~mask).any()
        if mask.sum() > 20:
            assert (np.abs(rgb - clean).max(axis=2) > 3)[mask].mean() > 0.8
            covered += 1
    assert covered > spec.frames // 2
    fractions = [(float(r["drop_fraction"]), float(r["debris_fraction"])) for r in _labels(gt)]
    assert max(d for d, _ in fractions) > 0.01 and max(b for _, b in fractions) > 0.005


def test_flush_frames_are_labelled_and_washed_out(severe):
    root, spec, res = severe
    seq, gt = root / "severe", root / "groundtruth" / "severe"
    assert len(res.flush_intervals) == 2
    assert all(b - a == spec.flush_frames for a, b in res.flush_intervals)
    flushed = {i for a, b in res.flush_intervals for i in range(a, b)}
    labels = _labels(gt)
    assert {int(r["frame"]) for r in labels if r["flush"] == "1"} == flushed
    view = _grey(seq / "depth" / "0000_depth.tiff") > 0

    def grey(path: Path) -> np.ndarray:
        return cv2.cvtColor(_rgb(path), cv2.COLOR_RGB2GRAY)[view].astype(np.float64)

    for i in range(spec.frames):
        rgb, clean = grey(seq / "rgb" / f"{i:04d}.png"), grey(gt / "clean" / f"{i:04d}.png")
        corr = np.corrcoef(rgb, clean)[0, 1]
        if i in flushed:  # bright, flat and unrelated to the scene behind the water
            assert rgb.mean() > 170 > clean.mean()
            assert rgb.std() < 0.5 * clean.std() and abs(corr) < 0.4
        else:
            assert corr > 0.8


def test_lens_contamination_persists_drifts_and_renews(severe):
    root, spec, res = severe
    gt = root / "groundtruth" / "severe"
    masks = [_grey(gt / "transient" / f"{i:04d}.png") > 0 for i in range(spec.frames)]
    ious = [np.sum(a & b) / max(np.sum(a | b), 1) for a, b in zip(masks, masks[1:])]
    assert np.median(ious) > 0.85  # it stays on the lens from frame to frame
    assert not np.array_equal(masks[0], masks[12])  # but moves
    blobs = build_scene(spec).blobs
    assert any(b.stop < spec.frames for b in blobs) and any(b.start > 0 for b in blobs)


def test_depth_corruption_only_under_covered_lens(tmp_path, twins):
    root, _, off = twins
    res = generate_sequence(tmp_path, _spec(name="corrupt", depth_corruption=True))
    seq, gt = res.sequence_dir, res.groundtruth_dir
    touched = 0
    for i in range(res.frames):
        d = _grey(seq / "depth" / f"{i:04d}_depth.tiff")
        ref = _grey(root / "off" / "depth" / f"{i:04d}_depth.tiff")
        mask = _grey(gt / "transient" / f"{i:04d}.png") > 0
        assert np.array_equal(d[~mask], ref[~mask])
        touched += int((d[mask] != ref[mask]).any())
    assert touched > res.frames // 2
    d = _depth_mm(seq, 3)
    assert np.any(np.isclose(d, 2.0, atol=0.01))  # debris sits at the lens, 2 mm away


def test_same_spec_gives_byte_identical_files(tmp_path, twins):
    root, on, _ = twins
    again = generate_sequence(tmp_path, _spec(name="on"))
    assert _tree_digest(again.sequence_dir) == _tree_digest(on.sequence_dir)
    assert _tree_digest(again.groundtruth_dir) == _tree_digest(on.groundtruth_dir)


def test_scene_does_not_depend_on_resolution(twins, severe):
    root, on, _ = twins
    sroot, _, _ = severe
    assert (root / "on" / "pose.txt").read_bytes() == (sroot / "severe" / "pose.txt").read_bytes()


def test_root_holds_one_camera(tmp_path):
    generate_sequence(tmp_path, _spec(name="a", frames=20, flush_count=0))
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(InputError, match="camera_intrinsics.txt"):
        generate_sequence(tmp_path, _spec(name="b", frames=20, flush_count=0, width=160,
                                          height=128))
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_real_sequence_is_never_replaced(tmp_path):
    (tmp_path / "c1_cecum_t1_v1" / "rgb").mkdir(parents=True)
    with pytest.raises(InputError, match="not a synthetic sequence"):
        generate_sequence(tmp_path, _spec(name="c1_cecum_t1_v1", frames=10, flush_count=0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c1_cecum_t1_v1"]


def test_failure_leaves_no_partial_output(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(gen, "_write_mesh", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_sequence(tmp_path, _spec(name="x", frames=20, flush_count=0))
    assert list(tmp_path.iterdir()) == []


def test_coverage_truth_flags_every_face_a_pixel_saw(severe):
    """coverage_mesh.obj (C3VDv2's convention, any pixel of any frame) and the clear-lens one
    (no flush frame, no pixel behind a drop or debris), checked against the depth maps: the face
    under each valid depth pixel of a clean frame is flagged in both; a flush frame's faces only
    in the dataset's."""
    from endomd_batch.coverage.obj_io import read_coverage_obj

    root, spec, res = severe
    seq, gt = root / "severe", root / "groundtruth" / "severe"
    v, f, seen = read_coverage_obj(seq / "coverage_mesh.obj")
    v2, f2, clear = read_coverage_obj(gt / "coverage_clear_mesh.obj")
    assert np.array_equal(v, v2) and np.array_equal(f, f2)
    assert not (clear & ~seen).any() and 0 < clear.sum() < seen.sum() < len(f)
    intr = read_intrinsics(root / "camera_intrinsics.txt")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                        o3d.core.Tensor(f.astype(np.uint32)))
    flush = [int(r["frame"]) for r in _labels(gt) if r["flush"] == "1"]

    def faces_seen_by(i: int, mask_out: bool) -> np.ndarray:
        d = _depth_mm(seq, i)
        ok = (d > 0) & (d < 99.9)
        if mask_out:
            ok &= _grey(gt / "transient" / f"{i:04d}.png") == 0
        vv, uu = np.nonzero(ok)
        rays = unproject(intr, uu, vv)
        world = (rays * (d[ok] / rays[:, 2])[:, None]) @ _poses(seq)[i][:3, :3].T \
            + _poses(seq)[i][:3, 3]
        hit = scene.compute_closest_points(o3d.core.Tensor(world.astype(np.float32)))
        return np.unique(hit["primitive_ids"].numpy())

    clean = faces_seen_by(0, mask_out=True)  # frame 0: before any flush
    assert seen[clean].mean() > 0.995 and clear[clean].mean() > 0.995
    washed = faces_seen_by(flush[len(flush) // 2], mask_out=False)
    only_then = washed[~clear[washed]]
    assert len(only_then) and seen[only_then].all()  # what only the flush saw: not "clear"


def test_a_retreat_backs_the_camera_up_and_comes_back():
    spec = _spec(flush_count=0, retreat_mm=2.0, retreat_at=0.5)
    scene = build_scene(spec)
    z = scene.poses[:, :3, 2]
    progress = np.concatenate([[0.0], np.cumsum(
        np.einsum("ij,ij->i", np.diff(scene.poses[:, :3, 3], axis=0), z[:-1]))])
    back = np.flatnonzero(np.diff(progress) < 0)
    assert len(back) and back[0] >= int(0.5 * (spec.frames - 1)) - 1
    peak = progress[: back[0] + 1].max()
    assert peak - progress[back[-1] + 1] == pytest.approx(2.0, abs=0.35)
    assert progress[-1] > peak  # it advanced past where it had been
    # a spec without a retreat writes the YAML it wrote before the option existed
    assert "retreat" not in _spec(flush_count=0).to_yaml() and "retreat_mm" in spec.to_yaml()
