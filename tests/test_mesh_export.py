"""mesh.ply: TSDF fusion of rendered static RGB-D recovers a known surface; floaters are removed."""

import numpy as np
import pytest
import torch

from endomd_batch.export.frames_csv import FrameRow
from endomd_batch.export.mesh import (
    canonical_mesh,
    fuse_tsdf,
    reliable_keyframes,
    remove_fragments,
    render_static_views,
    write_mesh,
)
from endomd_batch.export.settings import ExportSettings
from endomd_batch.splat.field import Gaussians
from endomd_batch.splat.ply import write_ply
from endomd_batch.splat.settings import RenderSettings

PLANE_Z = 30.0
W, H = 80, 64
K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])


def _scene(tmp_path, blob: bool):
    """Gaussians tiling the plane z = 30 mm (+ a small blob floating 12 mm in front of it)."""
    xs = np.arange(-24.0, 24.0, 0.5)
    gx, gy = np.meshgrid(xs, xs * 0.8)
    pts = [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, PLANE_Z)], 1)]
    if blob:
        b = np.stack(np.meshgrid(*[np.arange(-0.6, 0.61, 0.3)] * 3), -1).reshape(-1, 3)
        pts.append(b + [3.0, 2.0, 18.0])
    means = np.concatenate(pts).astype(np.float32)
    n = len(means)
    g = Gaussians(
        means=torch.from_numpy(means),
        log_scales=torch.full((n, 1), float(np.log(0.4))),
        logit_opacities=torch.full((n,), 4.0),
        colors=torch.full((n, 3), 0.6),
        quats=None,
    )
    path = tmp_path / "static_gaussians.ply"
    write_ply(path, g)
    return path


def _poses():
    out = []
    for dx in (-2.0, 0.0, 2.0):
        T = np.eye(4)
        T[0, 3] = dx
        out.append(T)
    return out


@pytest.fixture
def settings():
    return ExportSettings(voxel_mm=0.5, trunc_mm=2.0, min_fragment_fraction=0.2)


def test_fused_mesh_lies_on_the_rendered_plane(tmp_path, settings, one_torch_thread):
    views = render_static_views(_scene(tmp_path, blob=False), K, W, H, _poses(),
                                RenderSettings(), settings)
    assert all((v.depth_mm > 0).mean() > 0.9 for v in views)
    mesh = fuse_tsdf(views, settings)
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000
    # the surface is where the plane is, to a fraction of a voxel
    assert np.abs(np.median(v[:, 2]) - PLANE_Z) < 0.1
    assert np.percentile(np.abs(v[:, 2] - PLANE_Z), 99) < settings.voxel_mm


def test_small_disconnected_fragments_are_removed(tmp_path, settings, one_torch_thread):
    views = render_static_views(_scene(tmp_path, blob=True), K, W, H, _poses(),
                                RenderSettings(), settings)
    mesh = fuse_tsdf(views, settings)
    z = np.asarray(mesh.vertices)[:, 2]
    assert (z < 22).any()  # the blob made it into the TSDF
    mesh, removed = remove_fragments(mesh, settings)
    z = np.asarray(mesh.vertices)[:, 2]
    assert removed > 0 and not (z < 22).any()
    assert np.abs(np.median(z) - PLANE_Z) < 0.1


def test_canonical_mesh_bytes_do_not_depend_on_extraction_order(tmp_path, settings,
                                                                one_torch_thread):
    import open3d as o3d

    views = render_static_views(_scene(tmp_path, blob=False), K, W, H, _poses(),
                                RenderSettings(), settings)
    mesh = fuse_tsdf(views, settings)
    shuffled = o3d.geometry.TriangleMesh(mesh)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(mesh.vertices))
    inv = np.argsort(perm)
    shuffled.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices)[perm])
    shuffled.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[perm])
    tri = inv[np.asarray(mesh.triangles)]
    tri = np.roll(tri[rng.permutation(len(tri))], 1, axis=1)  # also rotate each triangle
    shuffled.triangles = o3d.utility.Vector3iVector(tri.astype(np.int32))
    write_mesh(tmp_path / "a.ply", canonical_mesh(mesh))
    write_mesh(tmp_path / "b.ply", canonical_mesh(shuffled))
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    assert not list(tmp_path.glob(".*.part*"))  # atomic writes leave no temporary behind


def frame_row(frame: int, keyframe: bool, gate: bool = True) -> FrameRow:
    return FrameRow(frame=frame, gate=gate, rho=0.5, n_valid=100, relocalized=False,
                    keyframe=keyframe, track_ms=1.0, map_ms=1.0, n_static=10, path="tracked",
                    mapped=True)


def test_only_reliable_keyframes_are_fused():
    rows = [frame_row(0, keyframe=True), frame_row(1, keyframe=False),
            frame_row(2, keyframe=True, gate=False), frame_row(3, keyframe=True)]
    assert reliable_keyframes(rows, 10) == [0, 3]
    many = [frame_row(i, keyframe=True) for i in range(100)]
    picked = reliable_keyframes(many, 5)
    assert picked == [0, 25, 50, 74, 99]


def test_export_settings_reject_a_truncation_below_the_voxel():
    with pytest.raises(ValueError, match="trunc_mm"):
        ExportSettings(voxel_mm=2.0, trunc_mm=1.0)


def test_mesh_views_keep_only_the_covered_pixels_at_the_surface_depth(tmp_path, settings):
    """The views fused into the mesh: depth where the static silhouette passes min_alpha — the
    plane's 30 mm, or the blob's ~18 mm in front of it — and 0 where the view leaves the map;
    colours the map's 0.6 grey in 8 bits wherever the map covers the pixel."""
    from endomd_batch.config import EndoMDConfig

    ply = _scene(tmp_path, blob=True)
    cfg = EndoMDConfig(device="cpu")
    poses = _poses()
    poses[-1][0, 3] = 15.0  # past the plane's edge: part of the view is empty
    views = render_static_views(ply, K, W, H, poses, cfg.render, settings)
    assert len(views) == len(poses)
    empty_seen = False
    for view in views:
        d = view.depth_mm
        kept = d > 0
        assert kept.mean() > 0.3
        on_plane = np.abs(d[kept] - PLANE_Z) < 1.0
        on_blob = np.abs(d[kept] - 18.0) < 2.0
        assert (on_plane | on_blob).mean() > 0.97  # no depth between the surfaces
        empty_seen = empty_seen or bool((~kept).mean() > 0.05)
        grey = np.abs(view.rgb[kept].astype(int) - 153) <= 30  # 0.6 × 255, lit
        assert grey.mean() > 0.9
    assert empty_seen
