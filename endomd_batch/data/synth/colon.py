"""The colon model: a curved tube with a varying radius and haustral folds, as a triangle mesh.

Built on a (ring, angle) grid around a smooth random centreline parametrised by arc length ℓ
(mm). Ring frames are parallel-transported, so the tube does not twist. Each vertex carries
texture coordinates (ℓ, θ·R0) in mm, so the mucosa texture is isotropic and resolution-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from endomd_batch.data.synth.noise import SmoothNoise1D

RING_SPACING_MM = 0.5  # resolves folds of ≥ 1.3 mm half-width
N_ANGLES = 160
FOLD_HALF_WIDTH_MM = (1.3, 2.2)
FOLD_TILT_MM = 2.0
CROSS_SECTION_TRIANGULARITY = 0.06  # the taeniae make the lumen slightly triangular


@dataclass(frozen=True)
class ColonMesh:
    """Triangle mesh of the lumen wall in mm (world frame), plus its centreline."""

    grid: np.ndarray  # (K, N_ANGLES + 1, 3) vertex positions; last column repeats the first
    normals_grid: np.ndarray  # (K, N_ANGLES + 1, 3) unit normals pointing into the lumen
    ell: np.ndarray  # (K,) arc length of each ring along the centreline
    centre: np.ndarray  # (K, 3) centreline points
    tangent: np.ndarray  # (K, 3)
    normal: np.ndarray  # (K, 3) parallel-transported frame, normal ⟂ tangent
    binormal: np.ndarray  # (K, 3)
    min_radius: np.ndarray  # (K,) smallest wall distance of each ring (clearance)
    radius_mm: float  # R0, the texture's circumference scale

    @property
    def circumference_mm(self) -> float:
        return 2.0 * np.pi * self.radius_mm

    @property
    def vertices(self) -> np.ndarray:
        return self.grid.reshape(-1, 3)

    @property
    def vertex_normals(self) -> np.ndarray:
        return self.normals_grid.reshape(-1, 3)

    @property
    def texcoords(self) -> np.ndarray:
        """(V, 2) per-vertex texture coordinates (ℓ mm, arc mm), seam column at arc = 2πR0."""
        k, n = self.grid.shape[:2]
        ell = np.repeat(self.ell, n)
        arc = np.tile(np.arange(n) * (self.circumference_mm / (n - 1)), k)
        return np.stack([ell, arc], axis=-1)

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3) int32 triangles over the seam-duplicated grid (for rendering)."""
        k, n = self.grid.shape[:2]
        return _grid_triangles(k, n, n, wrap=False)

    def export_mesh(self, colors: np.ndarray | None = None) -> o3d.geometry.TriangleMesh:
        """The same surface without the duplicated seam column, as an open3d mesh (mm)."""
        k, n = self.grid.shape[:2]
        m = n - 1
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector(self.grid[:, :m].reshape(-1, 3))
        mesh.triangles = o3d.utility.Vector3iVector(_grid_triangles(k, m, m, wrap=True))
        mesh.vertex_normals = o3d.utility.Vector3dVector(self.normals_grid[:, :m].reshape(-1, 3))
        if colors is not None:
            cols = colors.reshape(k, n, 3)[:, :m].reshape(-1, 3)
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(cols, 0.0, 1.0))
        return mesh

    def frame_at(self, ell: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centre, tangent, normal, binormal interpolated at arc lengths `ell` (…,)."""
        ell = np.asarray(ell, dtype=np.float64)
        if np.any(ell < self.ell[0]) or np.any(ell > self.ell[-1]):
            raise ValueError("arc length outside the colon model")
        out = [np.stack([np.interp(ell, self.ell, a[:, i]) for i in range(3)], axis=-1)
               for a in (self.centre, self.tangent, self.normal, self.binormal)]
        c, t, n, _ = out
        t = t / np.linalg.norm(t, axis=-1, keepdims=True)
        n = n - (n * t).sum(-1, keepdims=True) * t
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
        return c, t, n, np.cross(t, n)

    def clearance_at(self, ell: np.ndarray) -> np.ndarray:
        return np.interp(ell, self.ell, self.min_radius)


def _grid_triangles(k: int, n_cols: int, n_angles: int, wrap: bool) -> np.ndarray:
    """Two triangles per grid cell, wound so the face normal points into the lumen."""
    i, j = np.meshgrid(np.arange(k - 1), np.arange(n_angles if wrap else n_cols - 1),
                       indexing="ij")
    j1 = (j + 1) % n_cols if wrap else j + 1
    a = i * n_cols + j
    b = i * n_cols + j1
    c = (i + 1) * n_cols + j
    d = (i + 1) * n_cols + j1
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([b, d, c], -1).reshape(-1, 3)])
    return tris.astype(np.int32)


def _centreline(rng: np.random.Generator, ell: np.ndarray, bend_radius_mm: float
                ) -> np.ndarray:
    """Points at arc lengths `ell` of a smooth meandering curve, curvature ≤ 1/bend_radius."""
    n_terms = 3
    wavelengths = np.exp(rng.uniform(np.log(90.0), np.log(260.0), n_terms))
    weights = rng.uniform(0.5, 1.0, n_terms)
    weights /= weights.sum()
    omega = 2.0 * np.pi / wavelengths
    amp = 0.9 * weights / (bend_radius_mm * omega**2)  # Σ A ω² ≤ 0.9 κ_max bounds |P''|
    phase = rng.uniform(0.0, 2.0 * np.pi, n_terms)
    azim = rng.uniform(0.0, 2.0 * np.pi, n_terms)
    # sample densely in the curve parameter, then re-parametrise by arc length
    span = ell[-1] - ell[0]
    t = np.linspace(ell[0] - 0.1 * span, ell[-1] + 0.1 * span, int(1.2 * span / 0.1) + 2)
    w = np.sin(np.multiply.outer(t, omega) + phase) * amp
    pts = np.stack([(w * np.cos(azim)).sum(-1), (w * np.sin(azim)).sum(-1), t], axis=-1)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    arc += ell[0] - np.interp(ell[0], t, arc)  # arc length 0 at parameter value ell[0]
    return np.stack([np.interp(ell, arc, pts[:, i]) for i in range(3)], axis=-1)


def _parallel_transport(tangent: np.ndarray, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray]:
    n = np.empty_like(tangent)
    seed = rng.standard_normal(3)
    n0 = seed - seed.dot(tangent[0]) * tangent[0]
    n[0] = n0 / np.linalg.norm(n0)
    for i in range(1, len(tangent)):
        v = n[i - 1] - n[i - 1].dot(tangent[i]) * tangent[i]
        n[i] = v / np.linalg.norm(v)
    return n, np.cross(tangent, n)


def build_colon(rng: np.random.Generator, ell_start: float, ell_stop: float, radius_mm: float,
                radius_variation: float, fold_spacing_mm: float, fold_depth_mm: float,
                bend_radius_mm: float) -> ColonMesh:
    """A colon segment covering arc lengths [ell_start, ell_stop] (mm) of its centreline."""
    r_line, r_radius, r_folds, r_frame = rng.spawn(4)
    k = int(np.ceil((ell_stop - ell_start) / RING_SPACING_MM)) + 1
    ell = ell_start + np.arange(k) * RING_SPACING_MM
    centre = _centreline(r_line, ell, bend_radius_mm)
    tangent = np.gradient(centre, RING_SPACING_MM, axis=0)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    normal, binormal = _parallel_transport(tangent, r_frame)

    theta = np.arange(N_ANGLES + 1) * (2.0 * np.pi / N_ANGLES)
    slow = SmoothNoise1D(r_radius, 40.0, 160.0)
    twist = SmoothNoise1D(r_radius, 60.0, 200.0)
    base = radius_mm * (1.0 + radius_variation * np.clip(0.5 * slow(ell), -1.0, 1.0))
    shape = 1.0 + CROSS_SECTION_TRIANGULARITY * np.cos(3.0 * theta[None, :] + 0.5 * twist(ell)[:, None])
    r = base[:, None] * shape

    if fold_depth_mm > 0:
        gaps = fold_spacing_mm * r_folds.uniform(0.7, 1.3, int((ell_stop - ell_start) / (0.7 * fold_spacing_mm)) + 2)
        pos = ell_start + r_folds.uniform(0.0, fold_spacing_mm) + np.concatenate([[0.0], np.cumsum(gaps)])
        pos = pos[pos < ell_stop + 5.0]
        nf = len(pos)
        depth = fold_depth_mm * r_folds.uniform(0.6, 1.3, nf)
        width = r_folds.uniform(*FOLD_HALF_WIDTH_MM, nf)
        phase = r_folds.uniform(0.0, 2.0 * np.pi, nf)
        tilt = FOLD_TILT_MM * r_folds.uniform(-1.0, 1.0, nf)
        tilt_dir = r_folds.uniform(0.0, 2.0 * np.pi, nf)
        for f in range(nf):
            near = np.abs(ell - pos[f]) < 4.0 * width[f] + FOLD_TILT_MM + 1.0
            if not near.any():
                continue
            centre_f = pos[f] + tilt[f] * np.sin(theta - tilt_dir[f])  # (A,)
            across = np.exp(-(((ell[near, None] - centre_f[None, :]) / width[f]) ** 2))
            around = 0.35 + 0.65 * (0.5 + 0.5 * np.cos(3.0 * (theta - phase[f])))
            r[near] -= depth[f] * across * around[None, :]

    ring_dir = (np.cos(theta)[None, :, None] * normal[:, None, :]
                + np.sin(theta)[None, :, None] * binormal[:, None, :])
    grid = centre[:, None, :] + r[..., None] * ring_dir
    normals = _grid_normals(grid, centre)
    return ColonMesh(grid=grid, normals_grid=normals, ell=ell, centre=centre, tangent=tangent,
                     normal=normal, binormal=binormal, min_radius=r.min(axis=1),
                     radius_mm=float(radius_mm))


def _grid_normals(grid: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Smooth vertex normals from grid derivatives (periodic in angle), pointing inwards."""
    d_ell = np.gradient(grid, axis=0)
    core = grid[:, :-1]
    d_ang = 0.5 * (np.roll(core, -1, axis=1) - np.roll(core, 1, axis=1))
    d_ang = np.concatenate([d_ang, d_ang[:, :1]], axis=1)
    n = np.cross(d_ell, d_ang)
    inward = centre[:, None, :] - grid
    n *= np.sign((n * inward).sum(-1, keepdims=True))
    return n / np.linalg.norm(n, axis=-1, keepdims=True)
