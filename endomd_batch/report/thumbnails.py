"""Mesh thumbnails for the cohort table: three fixed views of `mesh.ply` as PNG, ray-cast on the
CPU with open3d's `RaycastingScene` (headless; no OpenGL context, so it runs on any server).

The views are fixed by the mesh's own principal axes, so every sequence is shown the same way
whatever its pose in the world: *side* looks across the longest axis (a colon segment shows its
length), *top* along the axis of least extent, *end* down the longest axis (into the lumen).
Each pixel is the hit triangle's vertex colours interpolated at the hit point, times a headlight
term 0.35 + 0.65·|cos θ| (θ between the ray and the face normal) so that the shape reads; pixels
that miss the mesh are the background colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endomd_batch.atomic import write_bytes_atomic
from endomd_batch.errors import InputError
from endomd_batch.export.open3d_core import open3d_core

VIEWS = ("side", "top", "end")
BACKGROUND = (245, 245, 245)  # RGB, uint8
AMBIENT = 0.35


@dataclass(frozen=True)
class MeshArrays:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int
    colors: np.ndarray  # (V, 3) float64 in [0, 1]


def read_mesh(path: Path) -> MeshArrays:
    """Vertices, triangles and vertex colours of a triangle mesh PLY (grey without colours)."""
    o3d = open3d_core()

    path = Path(path)
    if not path.is_file():
        raise InputError("mesh not found", path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, np.float64)
    t = np.asarray(mesh.triangles, np.int64)
    if len(v) == 0 or len(t) == 0:
        raise InputError("not a readable triangle mesh (no vertices or triangles)", path)
    c = np.asarray(mesh.vertex_colors, np.float64)
    if c.shape != v.shape:
        c = np.full_like(v, 0.7)
    return MeshArrays(v, t, np.clip(c, 0.0, 1.0))


def principal_axes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and (3, 3) rows = axes of decreasing extent (PCA), with a deterministic sign."""
    centre = vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(vertices - centre, full_matrices=False)
    axes = vt.copy()
    for k in range(3):  # sign: the largest component positive, so a view never flips at random
        if axes[k, np.argmax(np.abs(axes[k]))] < 0:
            axes[k] = -axes[k]
    if np.linalg.det(axes) < 0:
        axes[2] = -axes[2]
    return centre, axes


def view_directions(axes: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per view: (direction the camera looks along, up vector)."""
    a0, a1, a2 = axes
    return {"side": (-a1, a2), "top": (-a2, a1), "end": (-a0, a1)}


def raycasting_scene(mesh: MeshArrays):
    o3d = open3d_core()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


def render_view(mesh: MeshArrays, look: np.ndarray, up: np.ndarray, width: int, height: int,
                fov_deg: float = 40.0, scene=None) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of the mesh seen along `look` with `up` at the top;
    `fov_deg` is the vertical field of view; `scene`: the mesh's RaycastingScene, if built."""
    o3d = open3d_core()

    look = look / np.linalg.norm(look)
    up = up - look * float(up @ look)
    up = up / np.linalg.norm(up)
    right = np.cross(look, up)
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    rel = mesh.vertices - centre
    # back off until the mesh's extent across the view fits both fields of view, with a margin
    tan_v = np.tan(np.radians(fov_deg) / 2)
    tan_h = tan_v * width / height
    x, y, z = rel @ right, rel @ up, rel @ look
    dist = float(np.max(np.maximum(np.abs(x) / tan_h, np.abs(y) / tan_v) * 1.08 - z))
    dist = max(dist, 1e-6)
    eye = centre - dist * look
    scene = scene if scene is not None else raycasting_scene(mesh)
    f = (height / 2) / tan_v
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    R = np.stack([right, -up, look])  # camera x right, y down, z forward (open3d's pinhole)
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, -R @ eye
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(w2c), int(width),
                                     int(height))
    hit = scene.cast_rays(rays)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    ok = np.isfinite(hit["t_hit"].numpy())
    img = np.empty((height, width, 3), np.float64)
    img[:] = np.asarray(BACKGROUND, np.float64) / 255.0
    if ok.any():
        tri = mesh.triangles[prim[ok]]
        u, v = uv[ok, 0:1], uv[ok, 1:2]
        # open3d's primitive_uvs are the barycentric weights of vertices 1 and 2
        col = ((1 - u - v) * mesh.colors[tri[:, 0]] + u * mesh.colors[tri[:, 1]]
               + v * mesh.colors[tri[:, 2]])
        d = rays.numpy()[..., 3:][ok].astype(np.float64)
        cos = np.abs((normals[ok] * d).sum(-1)) / np.maximum(
            np.linalg.norm(normals[ok], axis=-1) * np.linalg.norm(d, axis=-1), 1e-12)
        img[ok] = col * (AMBIENT + (1 - AMBIENT) * cos)[:, None]
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def write_thumbnails(mesh_path: Path, out_dir: Path, width: int = 160,
                     height: int = 120) -> list[Path]:
    """`out_dir/thumb_{side,top,end}.png` of the mesh (written atomically); returns the paths."""
    mesh = read_mesh(mesh_path)
    _, axes = principal_axes(mesh.vertices)
    scene = raycasting_scene(mesh)
    paths = []
    for name, (look, up) in view_directions(axes).items():
        rgb = render_view(mesh, look, up, width, height, scene=scene)
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise InputError("could not encode the thumbnail", out_dir / f"thumb_{name}.png")
        p = Path(out_dir) / f"thumb_{name}.png"
        write_bytes_atomic(p, png.tobytes())
        paths.append(p)
    return paths
