"""`mesh.ply`: TSDF fusion of the *rendered static* RGB-D at the reliable keyframes.

The static field is rendered (not the recorded frames) so that water drops, debris and flushes,
which the transient field explains, never enter the mesh; only reliable keyframes are fused
(gate open), so frames tracked blind cannot smear the surface. Small disconnected pieces (floaters
from stray Gaussians) are removed. Units mm, world = the estimated map frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomd_batch.atomic import atomic_path
from endomd_batch.errors import InputError
from endomd_batch.export.frames_csv import FrameRow, read_frames_csv
from endomd_batch.export.open3d_core import open3d_core
from endomd_batch.export.settings import ExportSettings
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.splat.settings import RenderSettings
from endomd_batch.splat.static_map import StaticMapRenderer


@dataclass(frozen=True)
class RGBDView:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) float32, 0 = not fused
    K: np.ndarray  # (3, 3)
    c2w: np.ndarray  # (4, 4) camera-to-world, mm


@dataclass(frozen=True)
class MeshResult:
    path: Path
    n_views: int
    n_vertices: int
    n_triangles: int
    n_removed_triangles: int
    seconds: float


def reliable_keyframes(rows: list[FrameRow], max_views: int) -> list[int]:
    """Original frame indices of the keyframes with an open gate (frames.csv rows), at most
    `max_views` of them, evenly spaced."""
    frames = [r.frame for r in rows if r.keyframe and r.gate]
    if len(frames) > max_views:
        pick = np.linspace(0, len(frames) - 1, max_views).round().astype(int)
        frames = [frames[i] for i in pick]
    return frames


def render_static_views(ply_path: Path, K: np.ndarray, width: int, height: int,
                        poses_c2w: list[np.ndarray], render_settings,
                        settings: ExportSettings, device: str = "cpu") -> list[RGBDView]:
    """Render the static field of `ply_path` at each pose (on `device`: the worker's GPU renders
    hundreds of full-size keyframes in seconds); depth kept where alpha ≥ min_alpha."""
    renderer = StaticMapRenderer(ply_path, K, width, height, render_settings, device)
    views = []
    for c2w in poses_c2w:
        res = renderer(c2w)
        # the silhouette-normalised depth is unreliable where few Gaussians cover a pixel
        depth = np.where((res.alpha >= settings.min_alpha) & np.isfinite(res.depth), res.depth, 0.0)
        rgb = (res.rgb * 255.0).round().astype(np.uint8)
        views.append(RGBDView(rgb, depth.astype(np.float32), np.asarray(K, np.float64),
                              np.asarray(c2w, np.float64)))
    return views


def fuse_tsdf(views: list[RGBDView], settings: ExportSettings):
    """open3d ScalableTSDFVolume over the views (0.19's `ScalableTSDFVolume`; design §5)."""
    o3d = open3d_core()

    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=settings.voxel_mm, sdf_trunc=settings.trunc_mm,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    for v in views:
        h, w = v.depth_mm.shape
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2])
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(v.rgb)),
            o3d.geometry.Image(np.ascontiguousarray(v.depth_mm)),
            depth_scale=1.0, depth_trunc=settings.depth_max_mm, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.linalg.inv(v.c2w))
    return vol.extract_triangle_mesh()


def remove_fragments(mesh, settings: ExportSettings) -> tuple[object, int]:
    """Drop connected pieces smaller than the settings allow; returns (mesh, triangles removed)."""
    n = len(mesh.triangles)
    if n == 0:
        return mesh, 0
    labels, counts, _ = mesh.cluster_connected_triangles()
    labels, counts = np.asarray(labels), np.asarray(counts)
    keep_min = max(settings.min_fragment_triangles,
                   settings.min_fragment_fraction * counts.max())
    small = counts[labels] < keep_min
    mesh.remove_triangles_by_mask(small)
    mesh.remove_unreferenced_vertices()
    return mesh, int(small.sum())


def canonical_mesh(mesh):
    """The same mesh with vertices and triangles sorted, so equal geometry gives equal bytes."""
    o3d = open3d_core()

    v = np.asarray(mesh.vertices)
    order = np.lexsort(v.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    out = o3d.geometry.TriangleMesh()
    out.vertices = o3d.utility.Vector3dVector(v[order])
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    tri = rank[np.asarray(mesh.triangles)] if len(mesh.triangles) else np.zeros((0, 3), int)
    if len(tri):
        # rotate each triangle so its smallest index comes first (keeps the winding)
        first = np.argmin(tri, axis=1)
        tri = np.take_along_axis(tri, (first[:, None] + np.arange(3)) % 3, axis=1)
        tri = tri[np.lexsort(tri.T[::-1])]
    out.triangles = o3d.utility.Vector3iVector(tri.astype(np.int32))
    return out


def write_mesh(path: Path, mesh) -> None:
    o3d = open3d_core()

    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_normals=False):
            raise InputError("open3d could not write the mesh", path)


def export_mesh(out_dir: Path, store_path: Path, settings: ExportSettings,
                render: RenderSettings, device: str = "cpu") -> MeshResult:
    """Fuse `out_dir`'s static field at its reliable keyframes into `out_dir/mesh.ply`; the
    config sections it reads are those of STAGE_CONFIG_SECTIONS["export"]."""
    from endomd_batch.data.framestore import FrameStore
    from endomd_batch.export.tum import read_tum

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    outs = SequenceOutputs(out_dir)
    for path in outs.slam_inputs_of_export:
        if not path.is_file():
            raise InputError(f"{path.name} missing: run the slam stage first", path)
    rows = read_frames_csv(outs.frames_csv)
    ts, poses = read_tum(outs.trajectory)
    by_frame = {int(round(t)): p for t, p in zip(ts, poses)}
    frames = [f for f in reliable_keyframes(rows, settings.max_views) if f in by_frame]
    if not frames:
        raise InputError("no reliable keyframe with a pose: nothing to fuse", outs.frames_csv)
    with FrameStore(store_path) as store:
        K, width, height = store.K, store.width, store.height
    views = render_static_views(outs.static_ply, K, width, height,
                                [by_frame[f] for f in frames], render, settings, device)
    mesh = fuse_tsdf(views, settings)
    mesh, removed = remove_fragments(mesh, settings)
    mesh = canonical_mesh(mesh)
    if len(mesh.triangles) == 0:
        raise InputError(f"TSDF fusion of {len(views)} rendered views gave an empty mesh "
                         "(check export.voxel_mm / trunc_mm / min_alpha)", out_dir)
    path = outs.mesh
    write_mesh(path, mesh)
    return MeshResult(path, len(views), len(mesh.vertices), len(mesh.triangles), removed,
                      time.perf_counter() - t0)
