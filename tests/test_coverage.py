"""The coverage model on geometry built here: a straight tube, a tube with a one-sided fold,
masked pixels, the seam of the unrolled grid, and the C3VDv2 coverage-mesh convention."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from endomd_batch.coverage.centreline import camera_progress, centreline_from_poses
from endomd_batch.coverage.holes import find_holes, label_blind
from endomd_batch.coverage.obj_io import read_coverage_obj, write_coverage_obj
from endomd_batch.coverage.observe import FrameRays, camera_rays, observed_cells, store_rays
from endomd_batch.coverage.ply_io import read_coverage_ply, write_coverage_ply
from endomd_batch.coverage.settings import CoverageSettings
from endomd_batch.coverage.tube import build_tube
from endomd_batch.errors import InputError

RADIUS = 12.0
W, H = 96, 80
F_PX = 40.0  # focal length: half-angle of the view atan(48/40) ≈ 50° across the width
K = np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1.0]])


def tube_scene(length: float, fold_at: float | None = None, fold_depth: float = 5.0):
    """A tube along +z (radius RADIUS), optionally with a steep fold at z = fold_at on the +x
    side only (clock 90° for a camera looking along +z with image up = −y)."""
    z = np.arange(-10.0, length + 10.0, 0.25)
    th = np.radians(np.arange(0, 360, 2.0))
    r = np.full((len(z), len(th)), RADIUS)
    if fold_at is not None:
        side = np.clip(np.cos(th), 0, None) ** 4  # only around +x
        # a ridge rising over 1 mm and falling over 0.5 mm: its far side faces away from a
        # camera coming from −z
        ridge = np.interp(z, [fold_at - 1.0, fold_at, fold_at + 0.5], [0, 1, 0])
        r = r - fold_depth * ridge[:, None] * side[None, :]
    pts = np.stack([r * np.cos(th)[None, :], r * np.sin(th)[None, :],
                    np.broadcast_to(z[:, None], r.shape)], axis=-1)
    k, a = r.shape
    i, j = np.meshgrid(np.arange(k - 1), np.arange(a), indexing="ij")
    j1 = (j + 1) % a
    q = [i * a + j, i * a + j1, (i + 1) * a + j, (i + 1) * a + j1]
    tris = np.concatenate([np.stack([q[0], q[1], q[2]], -1).reshape(-1, 3),
                           np.stack([q[1], q[3], q[2]], -1).reshape(-1, 3)])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(pts.reshape(-1, 3).astype(np.float32)),
                        o3d.core.Tensor(tris.astype(np.uint32)))
    return scene


def forward_poses(z: np.ndarray) -> np.ndarray:
    """Cameras on the axis looking along +z, image x = world +x, image y = world +y."""
    p = np.tile(np.eye(4), (len(z), 1, 1))
    p[:, 2, 3] = z
    return p


def run(scene, poses, usable=None, settings=CoverageSettings()):
    line = centreline_from_poses(poses, settings.centreline_smoothing_mm, pad_mm=5.0)
    s_cam, _, _ = line.locate(poses[:, :3, 3])
    grid = build_tube(scene, line, float(s_cam.min()), float(s_cam.max()), settings.cell_mm,
                      settings.angle_cells)
    usable = np.ones((H, W), bool) if usable is None else usable
    cam, flat = camera_rays(K, W, H, 1)
    views = [FrameRays(p, *store_rays(cam, flat, usable, None)) for p in poses]
    obs = observed_cells(scene, grid, line, views, settings.wall_band)
    return line, grid, obs


def test_straight_tube_is_covered_but_where_the_cones_never_reach():
    scene = tube_scene(60.0)
    poses = forward_poses(np.arange(0.0, 40.0, 0.5))
    _, grid, obs = run(scene, poses)
    assert np.allclose(grid.radius, RADIUS, atol=0.05)
    assert grid.measured.all()
    # the wall beside the first camera is outside every view: the nearest wall the vertical
    # half-angle (atan(40/40) = 45°) reaches is RADIUS ahead at the top and bottom
    first_seen = grid.s[obs.any(axis=1)].min()
    assert first_seen > 4.0
    assert not obs[grid.s < 4.0].any()
    beyond = grid.s > RADIUS / np.tan(np.arctan2(H / 2, F_PX)) + 1.0
    assert obs[beyond].all()
    labels, holes = find_holes(~obs, grid.area, grid.s, grid.angle_deg, 2.0)
    assert len(holes) == 1 and holes[0].s_range_mm[0] == grid.s[0]


def test_fold_hides_its_far_side_at_its_position_and_clock_angle():
    scene = tube_scene(60.0, fold_at=25.0)
    poses = forward_poses(np.arange(0.0, 40.0, 0.5))
    _, grid, obs = run(scene, poses)
    labels, holes = find_holes(~obs, grid.area, grid.s, grid.angle_deg, 2.0)
    behind = [h for h in holes if 24.0 < h.s_mm < 28.0]
    assert len(behind) == 1, [h.as_dict() for h in holes]
    h = behind[0]
    assert 60.0 < h.angle_deg < 120.0  # +x is clock 3 (90°) for this camera
    assert h.s_range_mm[0] >= 24.5  # the fold's near side and crest were seen
    # the rest of the wall at that s, away from the fold, was seen
    row = int(np.argmin(np.abs(grid.s - 26.0)))
    far_side = (grid.angle_deg > 200) & (grid.angle_deg < 340)
    assert obs[row, far_side].all()


def test_masked_pixels_observe_nothing():
    scene = tube_scene(60.0)
    poses = forward_poses(np.arange(0.0, 40.0, 0.5))
    usable = np.ones((H, W), bool)
    usable[:, W // 2:] = False  # the right half of every frame behind a lens mask
    _, grid, obs = run(scene, poses, usable)
    right = (grid.angle_deg > 45) & (grid.angle_deg < 135)
    left = (grid.angle_deg > 225) & (grid.angle_deg < 315)
    assert not obs[:, right].any()
    assert obs[grid.s > 20, :][:, left].all()
    _, _, none = run(scene, poses, np.zeros((H, W), bool))
    assert not none.any()


def test_retreat_moves_progress_back_and_the_centreline_stays_single():
    z = np.concatenate([np.arange(0, 20, 0.5), np.arange(20, 12, -0.5), np.arange(12, 30, 0.5)])
    poses = forward_poses(z)
    s = camera_progress(poses)
    assert np.allclose(s, z - z[0])
    line = centreline_from_poses(poses, 6.0)
    assert np.all(np.diff(line.s) > 0) and np.isclose(line.s.max() - line.s.min(), 29.5, atol=0.3)
    assert np.allclose(line.points[:, :2], 0.0, atol=1e-9)


def test_blind_region_across_the_seam_is_one_hole():
    blind = np.zeros((6, 12), bool)
    blind[2:4, 0:2] = True
    blind[2:4, 10:12] = True
    blind[5, 5] = True
    lab = label_blind(blind)
    assert lab[2, 0] == lab[3, 11] != 0 and lab[5, 5] not in (0, lab[2, 0])
    area = np.ones(blind.shape)
    angles = (np.arange(12) + 0.5) * 30.0
    _, holes = find_holes(blind, area, np.arange(6.0), angles, 2.0)
    assert len(holes) == 1 and holes[0].area_mm2 == 8.0
    assert holes[0].angle_deg < 1.0 or holes[0].angle_deg > 359.0


def test_coverage_mesh_round_trips_and_reads_the_dataset_convention(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20, 3))
    f = rng.integers(0, 20, size=(30, 3))
    obs = rng.random(30) < 0.4
    write_coverage_obj(tmp_path / "c.obj", v, f, obs)
    v2, f2, o2 = read_coverage_obj(tmp_path / "c.obj")
    assert np.allclose(v2, v, atol=1e-5) and (f2 == f).all() and (o2 == obs).all()
    text = tmp_path / "c3vd.obj"  # a quad and a triangle as the dataset's writer shapes them
    text.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 1\n"
                    "f 1/1 2/1 3/1 4/1\nf 1/2 3/2 4/2\n")
    v3, f3, o3 = read_coverage_obj(text)
    assert f3.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]] and o3.tolist() == [True, True, False]
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="coverage texture index"):
        read_coverage_obj(bad)


def test_coverage_ply_carries_observed_and_open3d_reads_it(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    obs = np.array([1, 0, 1, 0], bool)
    write_coverage_ply(tmp_path / "c.ply", v, f, obs)
    v2, f2, o2 = read_coverage_ply(tmp_path / "c.ply")
    assert np.allclose(v2, v) and (f2 == f).all() and (o2 == obs).all()
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "c.ply"))
    assert len(mesh.triangles) == 2 and np.allclose(np.asarray(mesh.vertices), v)
    col = np.asarray(mesh.vertex_colors)
    assert col[0, 1] > col[0, 0] and col[1, 0] > col[1, 1]  # seen green, not seen red


def test_cell_deg_must_divide_the_circle():
    assert CoverageSettings(cell_deg=7.5).angle_cells == 48
    with pytest.raises(ValueError, match="does not divide 360"):
        CoverageSettings(cell_deg=7.0)


def test_coverage_settings_leave_the_slam_and_refine_hashes_alone():
    """The coverage stage comes after them: its section must not make a rerun redo the SLAM
    (the hashes equal those of a config without the section, as before the stage existed)."""
    from endomd_batch.config import EndoMDConfig
    from endomd_batch.stage_config import stage_config_hash

    base = EndoMDConfig().model_dump(mode="json")
    other = EndoMDConfig(coverage=CoverageSettings(cell_mm=2.0, view="store")).model_dump(
        mode="json")
    without = {k: v for k, v in base.items() if k != "coverage"}
    for stage in ("slam", "refine", "slam checkpoint"):
        h = [stage_config_hash(stage, c, None) for c in (base, other, without)]
        assert h[0] == h[1] == h[2], stage
    assert stage_config_hash("coverage", base, None) != stage_config_hash("coverage", other, None)


def test_a_cell_is_observed_when_half_of_it_was_seen():
    """One point in a cell does not make it seen (subcells 3: five of its nine parts must be);
    with subcells 1 it does."""
    scene = tube_scene(60.0)
    poses = forward_poses(np.arange(0.0, 40.0, 0.5))
    line = centreline_from_poses(poses, 6.0, pad_mm=5.0)
    grid = build_tube(scene, line, 0.0, 39.5, 1.0, 72)
    row, col = 20, 18  # s = 20.5 mm, clock 90–95°
    s0, a0 = grid.s[row] - 0.5, grid.angle_deg[col] - 2.5

    def wall(s, a):  # clock angle a (deg) → world point on the wall (up = −y, right = +x)
        t = np.radians(a)
        return np.array([RADIUS * np.sin(t), -RADIUS * np.cos(t), s])

    one = [FrameRays(np.eye(4), wall(s0 + 0.5, a0 + 2.5)[None, :], np.zeros((0, 3)))]
    assert observed_cells(scene, grid, line, one, 0.3, subcells=1)[row, col]
    assert not observed_cells(scene, grid, line, one, 0.3, subcells=3)[row, col]
    parts = [wall(s0 + (i + 0.5) / 3, a0 + (j + 0.5) * 5 / 3) for i in range(3) for j in range(3)]
    five = [FrameRays(np.eye(4), np.array(parts[:5]), np.zeros((0, 3)))]
    four = [FrameRays(np.eye(4), np.array(parts[:4]), np.zeros((0, 3)))]
    assert observed_cells(scene, grid, line, five, 0.3, subcells=3)[row, col]
    assert not observed_cells(scene, grid, line, four, 0.3, subcells=3)[row, col]
