"""The coverage stage's body: from a finished run's mesh, trajectory, frame log and masks to
coverage.ply, coverage_mesh.obj, coverage.json and the unrolled map coverage_map.png."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_text_atomic
from endomd_batch.coverage.centreline import Centreline, centreline_from_poses
from endomd_batch.coverage.holes import find_holes, nearest_frames
from endomd_batch.coverage.map_image import write_map_png
from endomd_batch.coverage.obj_io import write_coverage_obj
from endomd_batch.coverage.observe import FrameRays, camera_rays, observed_cells, store_rays
from endomd_batch.coverage.ply_io import write_coverage_ply
from endomd_batch.coverage.settings import CoverageSettings
from endomd_batch.coverage.source_view import SourceCamera, source_camera, source_points
from endomd_batch.coverage.tube import TubeGrid, build_tube, cell_index, tube_triangles
from endomd_batch.errors import InputError
from endomd_batch.export.frames_csv import FrameRow, read_frames_csv
from endomd_batch.outputs_contract import SequenceOutputs

SCHEMA_VERSION = 1
VIEW_SAMPLE_FRAMES = 16  # frames whose lit pixels give the scope's view area


@dataclass(frozen=True)
class CoverageResult:
    fraction: float
    explored_length_mm: float
    n_holes: int
    seconds: float


def scope_view(store) -> np.ndarray:
    """(H, W) bool: pixels that record light in some of a few frames spread over the store (the
    black corners of the scope's view never do)."""
    n = len(store)
    pick = np.unique(np.linspace(0, n - 1, min(n, VIEW_SAMPLE_FRAMES)).round().astype(int))
    view = np.zeros((store.height, store.width), bool)
    for p in pick:
        view |= store.frame(int(p)).rgb.max(axis=-1) > 0
    return view


def _mesh_scene(path: Path):
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError("no triangles: the coverage needs the reconstructed surface", path)
    tmesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tmesh)
    return scene


def _views(outs: SequenceOutputs, store, rows: list[FrameRow], by_frame: dict, settings: CoverageSettings,
           source: SourceCamera | None) -> Iterator[FrameRays]:
    """The gate-open frames with a pose, one at a time: through the source's omni view when
    `source` is given, else through the store's view."""
    from endomd_batch.export.exr import mask_name, read_alpha_exr

    position = {int(f): i for i, f in enumerate(store.frame_index)}
    if source is None:  # the store's view: its lit pixels and its sampled rays, once
        view = scope_view(store)
        cam, flat = camera_rays(store.K, store.width, store.height, settings.pixel_stride)
    for r in rows:
        f = r.frame
        if not r.gate or f not in by_frame or f not in position:
            continue
        lens_ok = None
        mask = outs.masks / mask_name(f)
        if mask.is_file():
            alpha = read_alpha_exr(mask)
            if alpha.shape != (store.height, store.width):
                raise InputError(f"mask is {alpha.shape[1]}x{alpha.shape[0]}, frames are "
                                 f"{store.width}x{store.height}", mask)
            lens_ok = alpha < settings.lens_alpha
        if source is not None:
            yield FrameRays(by_frame[f], source_points(source, f, store.K, lens_ok),
                            np.zeros((0, 3)))
            continue
        usable = view if lens_ok is None else view & lens_ok
        frame = store.frame(position[f])
        depth = np.where(frame.valid, frame.depth, 0.0) if settings.use_depth else None
        yield FrameRays(by_frame[f], *store_rays(cam, flat, usable, depth))


def _centreline_json(line: Centreline) -> dict:
    r = lambda a: np.round(a, 5).tolist()  # noqa: E731
    return {"s": r(line.s), "points": r(line.points), "tangent": r(line.tangent),
            "normal": r(line.normal), "binormal": r(line.binormal)}


def centreline_of(doc: dict) -> Centreline:
    """The centreline a coverage.json recorded."""
    c = doc["centreline"]
    return Centreline(**{k: np.asarray(c[k], np.float64) for k in
                         ("s", "points", "tangent", "normal", "binormal")})


@dataclass(frozen=True)
class RecordedGrid:
    """The unrolled grid a coverage.json recorded (the reader of `grid_json`)."""

    s: np.ndarray  # (S,) cell centres, mm
    cell_mm: float
    cell_deg: float
    observed: np.ndarray  # (S, A) bool
    labels: np.ndarray  # (S, A) hole numbers, 0 outside the listed holes
    area: np.ndarray  # (S, A) mm²

    @property
    def angle_deg(self) -> np.ndarray:
        return (np.arange(self.observed.shape[1]) + 0.5) * self.cell_deg

    def cell_of(self, s: np.ndarray, angle_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
        return cell_index(s, angle_deg, float(self.s[0]), self.cell_mm, self.cell_deg,
                          *self.observed.shape)


def recorded_grid(doc: dict) -> RecordedGrid:
    g = doc["grid"]
    observed = np.array([[c == "1" for c in row] for row in g["observed"]], bool)
    return RecordedGrid(s=g["s0_mm"] + np.arange(g["rows"]) * g["cell_mm"],
                        cell_mm=float(g["cell_mm"]), cell_deg=float(g["cell_deg"]),
                        observed=observed,
                        labels=np.asarray(g["hole"], np.int64).reshape(observed.shape),
                        area=np.asarray(g["area_mm2"], np.float64).reshape(observed.shape))


def grid_json(grid: TubeGrid, observed: np.ndarray, labels: np.ndarray) -> dict:
    return {"s0_mm": round(float(grid.s[0]), 5), "cell_mm": grid.cell_mm,
            "cell_deg": grid.cell_deg, "rows": len(grid.s), "cols": len(grid.angle_deg),
            "observed": ["".join("1" if o else "0" for o in row) for row in observed],
            "hole": labels.tolist(), "area_mm2": np.round(grid.area, 4).tolist(),
            "measured": ["".join("1" if o else "0" for o in row) for row in grid.measured]}


def _document(grid: TubeGrid, line: Centreline, observed: np.ndarray, labels: np.ndarray,
              holes: list, s_cam: np.ndarray, frames: np.ndarray, n_views: int) -> dict:
    """coverage.json's content."""
    total = float(grid.area.sum())
    seen = float(grid.area[observed].sum())
    hole_rows = []
    for h in holes:
        d = h.as_dict()
        near = nearest_frames(h.s_range_mm, s_cam, frames)
        d["frames"] = list(near) if near else None
        hole_rows.append(d)
    return {
        "schema_version": SCHEMA_VERSION,
        "definition": "observed: primary rays of gate-open frames, outside their lens masks, "
                      "met the wall (at their depth, else on mesh.ply) in at least half of the "
                      "cell's parts",
        "fraction": round(seen / total, 6) if total > 0 else 0.0,
        "explored_length_mm": round(float(s_cam.max() - s_cam.min()), 3),
        "wall_area_mm2": round(total, 3),
        "observed_area_mm2": round(seen, 3),
        "measured_fraction": round(float(grid.measured.mean()), 6),
        "median_radius_mm": round(float(np.median(grid.radius)), 4),
        "frames_used": n_views,
        "n_holes": len(holes),
        "holes": hole_rows,
        "grid": grid_json(grid, observed, labels),
        "centreline": _centreline_json(line),
    }


def compute_coverage(out_dir: Path, store_path: Path, settings: CoverageSettings
                     ) -> CoverageResult:
    """Write `out_dir`'s coverage outputs; InputError when an input is missing or unusable."""
    from endomd_batch.data.framestore import FrameStore
    from endomd_batch.export.tum import read_tum

    t0 = time.perf_counter()
    outs = SequenceOutputs(out_dir)
    for path in (outs.mesh, outs.trajectory, outs.frames_csv):
        if not path.is_file():
            raise InputError(f"{path.name} missing: run the export stage first", path)
    rows = read_frames_csv(outs.frames_csv)
    ts, poses = read_tum(outs.trajectory)
    if len(poses) < 2:
        raise InputError("fewer than two poses: no path to model the wall along",
                         outs.trajectory)
    frames = np.round(ts).astype(np.int64)
    by_frame = {int(f): p for f, p in zip(frames, poses)}
    scene = _mesh_scene(outs.mesh)
    line = centreline_from_poses(poses, settings.centreline_smoothing_mm, pad_mm=5.0)
    s_cam, _, _ = line.locate(poses[:, :3, 3])
    lo, hi = float(s_cam.min()), float(s_cam.max())
    grid = build_tube(scene, line, lo, hi, settings.cell_mm, settings.angle_cells)
    n_views = sum(1 for r in rows if r.gate and r.frame in by_frame)
    with FrameStore(store_path) as store:
        source = (source_camera(store, settings.pixel_stride)
                  if settings.view == "source" and settings.use_depth else None)
        # streamed: one frame's depth and mask in memory at a time
        observed = observed_cells(scene, grid, line,
                                  _views(outs, store, rows, by_frame, settings, source),
                                  settings.wall_band, settings.subcells)
    labels, holes = find_holes(~observed, grid.area, grid.s, grid.angle_deg,
                               settings.min_hole_mm2)
    doc = _document(grid, line, observed, labels, holes, s_cam, frames, n_views)
    doc["view"] = "source" if source is not None else "store"
    n_rows, n_ang = grid.radius.shape
    vertices = grid.points.reshape(-1, 3)
    faces = tube_triangles(n_rows, n_ang)
    obs_v = observed.reshape(-1)
    write_coverage_ply(outs.coverage_ply, vertices, faces, obs_v)
    write_coverage_obj(outs.coverage_obj, vertices, faces, obs_v[faces].sum(axis=1) >= 2)
    write_map_png(outs.coverage_map, observed, labels, grid.s, grid.cell_deg)
    # no run time in the file: the same inputs give the same bytes (resume, reruns)
    write_text_atomic(outs.coverage_json, json.dumps(doc, allow_nan=False) + "\n")
    return CoverageResult(doc["fraction"], hi - lo, len(holes), time.perf_counter() - t0)
