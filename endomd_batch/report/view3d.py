"""The interactive 3D view of one sequence (plotly, WebGL): two linked scenes side by side.

Left: `mesh.ply` (decimated with open3d's quadric decimation to at most `max_triangles`, vertex
colours kept) — fused from the *lit* static renders, so its colours are what the scope saw.
Right: the centres of `static_gaussians.ply` coloured by their stored colour 0.5 + C0·f_dc — the
*albedo* when the light model is on (`render.light_*`). Both: the estimated trajectory, the
ground truth brought into the estimate's frame by the inverse of the ATE's Umeyama alignment,
markers for gate-closed, relocalized, re-anchored and lost frames, and keyframe frusta. Every
layer is a legend entry (click to hide or show it in both scenes); dragging one scene turns the
other with it (a few lines of JS on plotly's relayout event).
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomd_batch.export.frames_csv import FrameRow
from endomd_batch.export.open3d_core import open3d_core
from endomd_batch.export.tum import read_tum
from endomd_batch.outputs_contract import SequenceOutputs

MAX_TRIANGLES = 60_000
MAX_POINTS = 60_000
CLUSTER_FIRST = 4  # meshes over 4 × the triangle budget are vertex-clustered before the quadric
# see-through by default: the scope moves inside the tube, so an opaque mesh hides the path
MESH_OPACITY = 0.5
DIV_ID = "view3d"


@dataclass
class SceneData:
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # vertices, triangles, colours
    mesh_triangles_in: int  # before decimation
    points: tuple[np.ndarray, np.ndarray] | None  # Gaussian centres, albedo colours in [0, 1]
    points_in: int  # Gaussians in the PLY
    est: np.ndarray  # (N, 3) estimated camera centres (the map's frame)
    frames: list[int]  # frame index per row of est
    gt: np.ndarray | None  # (M, 3) ground-truth centres in the map's frame
    poses: dict[int, np.ndarray]  # frame → camera-to-world
    mesh_decimation: str | None = None  # how the mesh was brought within the budget (None: not)
    blind: tuple[np.ndarray, np.ndarray] | None = None  # coverage.ply's unobserved triangles


def decimation_method(n_in: int, max_triangles: int) -> str | None:
    """How `decimated_mesh` brings n_in triangles within max_triangles (None: it keeps them)."""
    if n_in > CLUSTER_FIRST * max_triangles:
        return "vertex clustering, then quadric decimation"
    return "quadric decimation" if n_in > max_triangles else None


def decimated_mesh(path: Path, max_triangles: int = MAX_TRIANGLES):
    """(vertices, triangles, colours) of mesh.ply with at most max_triangles (open3d's quadric
    decimation, vertex colours kept), and the triangle count before."""
    o3d = open3d_core()

    mesh = o3d.io.read_triangle_mesh(str(path))
    n_in = len(mesh.triangles)
    if (decimation_method(n_in, max_triangles) or "").startswith("vertex clustering"):
        # the quadric is the slow part on a big mesh (1.1 M triangles: 44 s alone, 14 s after
        # clustering, measured on a shared 2-core CPU): cluster first (vertices and colours
        # averaged) to about CLUSTER_FIRST × the budget, with a cell whose area matches that
        # many triangles (a triangle ≈ half a cell's square)
        cell = float(np.sqrt(2.0 * mesh.get_surface_area() / (CLUSTER_FIRST * max_triangles)))
        mesh = mesh.simplify_vertex_clustering(
            voxel_size=cell, contraction=o3d.geometry.SimplificationContraction.Average)
    if len(mesh.triangles) > max_triangles:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_triangles))
        mesh.remove_unreferenced_vertices()
    v = np.asarray(mesh.vertices, np.float64)
    t = np.asarray(mesh.triangles, np.int64)
    c = np.asarray(mesh.vertex_colors, np.float64)
    if c.shape != v.shape:
        c = np.full_like(v, 0.7)
    return (v, t, np.clip(c, 0, 1)), n_in


def gaussian_points(path: Path, max_points: int = MAX_POINTS):
    """Centres and stored colours (0.5 + C0·f_dc, clipped to [0, 1]) of a 3DGS PLY, every k-th
    Gaussian when it holds more than max_points (deterministic)."""
    from endomd_batch.splat.ply import read_ply

    g = read_ply(path)
    means = g.means.double().numpy()
    colors = g.colors.double().clamp(0, 1).numpy()
    n = len(means)
    if n > max_points:
        keep = np.linspace(0, n - 1, max_points).round().astype(np.int64)
        means, colors = means[keep], colors[keep]
    return (means, colors), n


def gt_in_map_frame(out_dir: Path, metrics: dict, ts_e: np.ndarray,
                    P: np.ndarray) -> np.ndarray | None:
    """Ground-truth camera centres in the estimate's (= the map's) frame: T⁻¹·gt with T the
    evaluation's Umeyama alignment gt ≈ T·est (metrics.json), computed here if metrics lack it."""
    from endomd_batch.evaluate.trajectory import associate, ate

    gt_path = SequenceOutputs(out_dir).trajectory_gt
    if not gt_path.is_file():
        return None
    ts_g, Q = read_tum(gt_path)
    T = (metrics.get("trajectory") or {}).get("alignment_gt_from_est")
    if T is None:
        i_e, i_g = associate(ts_e, ts_g)
        if len(i_e) < 3:
            return None
        T = ate(P[i_e], Q[i_g]).alignment
    Ti = np.linalg.inv(np.asarray(T, np.float64))
    return Q[:, :3, 3] @ Ti[:3, :3].T + Ti[:3, 3]


def scene_data(out_dir: Path, metrics: dict, max_triangles: int = MAX_TRIANGLES,
               max_points: int = MAX_POINTS) -> SceneData:
    outs = SequenceOutputs(out_dir)
    ts_e, P = read_tum(outs.trajectory)
    mesh, n_tri = (decimated_mesh(outs.mesh, max_triangles)
                   if outs.mesh.is_file() else (None, 0))
    if mesh is not None and len(mesh[1]) == 0:
        mesh = None  # open3d reads a damaged PLY as an empty mesh (with a warning)
    pts, n_pts = (gaussian_points(outs.static_ply, max_points)
                  if outs.static_ply.is_file() else (None, 0))
    frames = [int(round(t)) for t in ts_e]
    return SceneData(mesh, n_tri, pts, n_pts, P[:, :3, 3], frames,
                     gt_in_map_frame(out_dir, metrics, ts_e, P), dict(zip(frames, P)),
                     decimation_method(n_tri, max_triangles) if mesh is not None else None,
                     blind_triangles(outs.coverage_ply))


def blind_triangles(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices, triangles) of the coverage tube where no corner was observed; None without a
    readable coverage.ply or without blind spots."""
    from endomd_batch.coverage.ply_io import read_coverage_ply
    from endomd_batch.errors import InputError

    if not path.is_file():
        return None
    try:
        v, f, obs = read_coverage_ply(path)
    except InputError:
        return None
    f = f[~obs[f].any(axis=1)]
    return (v, f) if len(f) else None


def _typed(a: np.ndarray) -> dict:
    """plotly.js's typed-array form of a 1-D array (float32 or int32, base64)."""
    a = np.ascontiguousarray(a, dtype=np.int32 if np.issubdtype(a.dtype, np.integer)
                             else np.float32)
    return {"dtype": "i4" if a.dtype == np.int32 else "f4",
            "bdata": base64.b64encode(a.tobytes()).decode("ascii")}


def _hex(colors: np.ndarray) -> list[str]:
    c = np.clip(np.asarray(colors) * 255 + 0.5, 0, 255).astype(np.uint8)
    return [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in c]


def frustum_lines(poses: list[np.ndarray], K: np.ndarray, width: int, height: int,
                  depth: float) -> np.ndarray:
    """(L, 3) polyline (NaN-separated) of camera frusta: apex to the four image corners at
    `depth` along the optical axis, and the far rectangle."""
    corners = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float)
    rays = corners @ np.linalg.inv(K).T * depth
    segs = []
    nan = np.full((1, 3), np.nan)
    for T in poses:
        c = T[:3, 3]
        far = rays @ T[:3, :3].T + c
        for q in far:
            segs += [c[None], q[None], nan]
        segs += [far, far[:1], nan]
    return np.concatenate(segs) if segs else np.zeros((0, 3))


def _default_camera(data: SceneData, pts: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    ratio: np.ndarray) -> dict:
    """Look at the map from the side, across its longest axis, with the first frame's image-up
    (−y of the camera; OpenCV convention) pointing up; plotly wants the eye in the scene box's
    units (data offset / range · aspect ratio)."""
    c = pts - pts.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    long_axis = vt[0]
    up = -data.poses[data.frames[0]][:3, 1]
    side = np.cross(long_axis, up)
    if np.linalg.norm(side) < 1e-6:
        side = vt[1]
    side = side / np.linalg.norm(side)
    d = side + 0.35 * up
    box = d / (hi - lo) * ratio
    box = 1.6 * box / np.linalg.norm(box)
    up_box = up / (hi - lo) * ratio
    return dict(eye=dict(x=float(box[0]), y=float(box[1]), z=float(box[2])),
                up=dict(x=float(up_box[0]), y=float(up_box[1]), z=float(up_box[2])))


def _heavy_traces(data: SceneData) -> list[dict]:
    """The mesh and the Gaussian centres as plain trace dicts with base64 typed arrays: plotly's
    validators check colour strings one by one (15 s for 60k markers), and these are built right
    here."""
    heavy = []
    if data.mesh is not None:
        v, t, c = data.mesh
        heavy.append(dict(
            type="mesh3d", scene="scene", x=_typed(v[:, 0]), y=_typed(v[:, 1]),
            z=_typed(v[:, 2]), i=_typed(t[:, 0]), j=_typed(t[:, 1]), k=_typed(t[:, 2]),
            vertexcolor=_hex(c), name=f"mesh ({len(t)} triangles)", showlegend=True,
            legendgroup="mesh", hoverinfo="skip", flatshading=False, opacity=MESH_OPACITY,
            lighting=dict(ambient=0.7, diffuse=0.4, specular=0.0, roughness=1.0, fresnel=0.0)))
    if data.blind is not None:
        v, t = data.blind
        heavy.append(dict(
            type="mesh3d", scene="scene", x=_typed(v[:, 0]), y=_typed(v[:, 1]),
            z=_typed(v[:, 2]), i=_typed(t[:, 0]), j=_typed(t[:, 1]), k=_typed(t[:, 2]),
            color="#d62728", opacity=0.55, name="blind spots (coverage)", showlegend=True,
            legendgroup="blind", hoverinfo="skip", flatshading=True))
    if data.points is not None:
        p, c = data.points
        heavy.append(dict(
            type="scatter3d", scene="scene2", x=_typed(p[:, 0]), y=_typed(p[:, 1]),
            z=_typed(p[:, 2]), mode="markers", marker=dict(size=2, color=_hex(c)),
            name=f"Gaussian centres ({len(p)})", legendgroup="gauss", showlegend=True,
            hoverinfo="skip"))
    return heavy


def _trajectory_layers(data: SceneData, rows: list[FrameRow], K: np.ndarray | None,
                       size: tuple[int, int] | None) -> list[tuple]:
    """(name, group, xyz, style) of every layer drawn in both scenes: the trajectories, the
    frames' events and the keyframe frusta."""
    layers = []  # (name, group, xyz, style) drawn in both scenes
    layers.append(("estimated trajectory", "est", data.est,
                   dict(mode="lines", line=dict(color="#1f77b4", width=5))))
    if data.gt is not None:
        layers.append(("ground truth (aligned)", "gt", data.gt,
                       dict(mode="lines", line=dict(color="#333", width=4, dash="dash"))))
    row_of = {r.frame: r for r in rows}
    idx = {f: i for i, f in enumerate(data.frames)}

    def pick(pred):
        return [idx[f] for f in data.frames if f in row_of and pred(row_of[f])]

    for name, group, pred, sym, color in (
            ("gate closed", "closed", lambda r: not r.gate, "x", "#d62728"),
            ("relocalized", "reloc", lambda r: r.path == "relocalized"
             or (r.relocalized and r.path != "reanchored"), "diamond", "#2ca02c"),
            ("re-anchored", "reanch", lambda r: r.path == "reanchored", "square", "#ff7f0e"),
            ("lost", "lost", lambda r: r.path == "lost", "circle-open", "#000")):
        sel = pick(pred)
        if sel:
            layers.append((f"{name} ({len(sel)})", group, data.est[sel],
                           dict(mode="markers", marker=dict(symbol=sym, size=5, color=color))))
    kf = [data.poses[f] for f in data.frames if f in row_of and row_of[f].keyframe]
    if kf:
        ext = [data.est]
        if data.mesh is not None:
            ext.append(data.mesh[0])
        allp = np.concatenate(ext)
        depth = 0.04 * float(np.linalg.norm(allp.max(0) - allp.min(0))) or 1.0
        if K is None or size is None:
            K, size = np.array([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]]), (2, 2)
        lines = frustum_lines(kf, K, size[0], size[1], depth)
        layers.append((f"keyframe frusta ({len(kf)})", "kf", lines,
                       dict(mode="lines", line=dict(color="#9467bd", width=2))))
    return layers


def _scene_layout(data: SceneData) -> dict:
    """Axes, aspect and camera shared by both scenes: the bounds of everything drawn."""
    bounds = [data.est] + ([data.mesh[0]] if data.mesh is not None else []) + \
             ([data.points[0]] if data.points is not None else [])
    allp = np.concatenate(bounds)
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.03 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    ratio = (hi - lo) / (hi - lo).max()
    axis = {n: dict(range=[float(lo[k]), float(hi[k])], title=f"{n} (mm)")
            for k, n in enumerate("xyz")}
    scene = dict(xaxis=axis["x"], yaxis=axis["y"], zaxis=axis["z"], aspectmode="manual",
                 aspectratio=dict(x=float(ratio[0]), y=float(ratio[1]), z=float(ratio[2])),
                 camera=_default_camera(data, allp, lo, hi, ratio))
    return scene


def view_figure(data: SceneData, rows: list[FrameRow], K: np.ndarray | None,
                size: tuple[int, int] | None):
    """The two-scene plotly figure (mesh | Gaussians), trajectory layers in both, as a figure
    dict (serialise with validate=False)."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=2, specs=[[{"type": "scene"}, {"type": "scene"}]],
                        horizontal_spacing=0.01, subplot_titles=(
                            "mesh.ply — lit colours (as the scope saw)",
                            "Gaussian centres — stored colour (albedo)"))
    heavy = _heavy_traces(data)
    layers = _trajectory_layers(data, rows, K, size)
    for name, group, xyz, style in layers:
        for col in (1, 2):
            fig.add_trace(go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], name=name,
                                       legendgroup=group, showlegend=col == 1,
                                       hoverinfo="skip" if group == "kf" else "name", **style),
                          row=1, col=col)
    scene = _scene_layout(data)
    buttons = []
    if data.mesh is not None:
        buttons = [dict(label=label, method="restyle", args=[{"opacity": op}, [0]])
                   for label, op in (("mesh see-through", MESH_OPACITY), ("mesh opaque", 1.0))]
    fig.update_layout(height=640, margin=dict(l=0, r=0, t=60, b=0),
                      scene=scene, scene2=scene, template="plotly_white",
                      updatemenus=[dict(type="buttons", direction="right", buttons=buttons,
                                        x=0.0, y=1.09, xanchor="left", yanchor="bottom",
                                        showactive=True)] if buttons else [],
                      legend=dict(orientation="h", y=-0.02, itemclick="toggle",
                                  itemdoubleclick="toggleothers", groupclick="togglegroup"))
    out = fig.to_dict()
    out["data"] = heavy + out["data"]  # the mesh first: the opacity buttons restyle trace 0
    return out


# Dragging one scene turns the other the same way (plotly links no 3D cameras by itself);
# plotly's to_html(post_script=...) fills in {plot_id}.
LINK_CAMERAS_JS = """
(function () {
  var gd = document.getElementById('{plot_id}');
  if (!gd || !gd.on) { return; }
  var busy = false;
  gd.on('plotly_relayout', function (ev) {
    if (busy) { return; }
    var pairs = [['scene.camera', 'scene2.camera'], ['scene2.camera', 'scene.camera']];
    for (var k = 0; k < pairs.length; k++) {
      if (ev[pairs[k][0]]) {
        var upd = {}; upd[pairs[k][1]] = ev[pairs[k][0]];
        busy = true;
        Plotly.relayout(gd, upd).then(function () { busy = false; }, function () { busy = false; });
        return;
      }
    }
  });
})();
"""
