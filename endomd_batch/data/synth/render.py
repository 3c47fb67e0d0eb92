"""Ray-cast rendering of the colon mesh through the omni camera.

Per pixel, the ray is `omni.unproject` at the integer pixel centre, exactly the model the
readers invert, so depth and poses agree with the camera model to float precision. The light
sits at the camera: irradiance ∝ (cos(incidence) + a small ambient share)/distance², plus a weak
wet-surface highlight.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from endomd_batch.data.omni import OmniIntrinsics, unproject
from endomd_batch.data.synth.colon import ColonMesh
from endomd_batch.data.synth.texture import MucosaTexture

CORNER_FRACTION = 0.07  # C3VD's octagonal black corners cover ≈ 7 % of the image
LIGHT_MM2 = 330.0  # exposure: irradiance 1 for a head-on wall at √330 ≈ 18 mm
SPECULAR_EXPONENT = 40.0
# light scattered back by the surrounding wall and below the surface: keeps grazing fold
# silhouettes from going pitch black (and aliasing into dotted lines at low resolution)
AMBIENT = 0.12
GAMMA = 1.0 / 2.2
BLACK_LEVEL = 0.1  # display black level: the far lumen fades to black, as in endoscopy video
FOOTPRINT_MIN_COS = 0.25


def view_mask(width: int, height: int) -> np.ndarray:
    """(H, W) bool, False in the four octagonal corners (≈ CORNER_FRACTION of the pixels)."""
    leg = np.sqrt(0.5 * CORNER_FRACTION * width * height)
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    du = np.minimum(u, width - u)
    dv = np.minimum(v, height - v)
    return (du[None, :] + dv[:, None]) >= leg


@dataclass(frozen=True)
class RenderedFrame:
    image: np.ndarray  # (H, W, 3) float32 display RGB in [0, 1], no noise, corners black
    depth_mm: np.ndarray  # (H, W) float64 z-depth along +z, 0 = no hit or masked corner
    normals: np.ndarray | None  # (H, W, 3) float32 camera-frame unit normals, 0 where no hit
    # (H, W) int64 index of the colon triangle each pixel's primary ray hit, -1 where none or
    # outside the view (the coverage ground truth)
    triangles: np.ndarray | None = None


class Renderer:
    """Renders one colon through one omni camera; build once, call per pose.

    Works on the flat list of in-view pixels (float32 where precision allows; depth in float64).
    """

    def __init__(self, colon: ColonMesh, texture: MucosaTexture, intr: OmniIntrinsics,
                 specular: float):
        self.intr = intr
        self.texture = texture
        self.specular = float(specular)
        h, w = intr.height, intr.width
        vv, uu = np.mgrid[0:h, 0:w]
        rays = unproject(intr, uu, vv)  # (H, W, 3), z = poly(ρ)
        self.view = view_mask(w, h) & (rays[..., 2] > 0)
        self.index = np.flatnonzero(self.view)
        unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        gu = np.linalg.norm(np.gradient(unit, axis=1), axis=-1)
        gv = np.linalg.norm(np.gradient(unit, axis=0), axis=-1)
        flat = rays.reshape(-1, 3)[self.index]
        self.rays = flat  # (P, 3) float64 camera rays of the in-view pixels
        self.ray_z = flat[:, 2].copy()
        self.ray_len = np.linalg.norm(flat, axis=-1).astype(np.float32)
        self.pixel_angle = np.maximum(gu, gv).reshape(-1)[self.index].astype(np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(colon.vertices.astype(np.float32)),
                                 o3d.core.Tensor(colon.triangles.astype(np.uint32)))
        self.tris = np.ascontiguousarray(colon.triangles.T)  # (3, F)
        # per-vertex attributes interpolated at the hit: texture coords (2) and normal (3)
        self.attrs = np.concatenate([colon.texcoords, colon.vertex_normals],
                                    axis=1).astype(np.float32)
        self._rays64 = np.ascontiguousarray(flat.T)  # (3, P)
        self._rays32 = self._rays64.astype(np.float32)
        # texture lookups run on a 2-D layout of the pixel list (cv2.remap limits sizes)
        self._cols = 512
        self._rows = -(-len(flat) // self._cols)

    def _as2d(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros(self._rows * self._cols, np.float32)
        out[: len(x)] = x
        return out.reshape(self._rows, self._cols)

    def render(self, c2w: np.ndarray, nthreads: int = 0, normals: bool = False) -> RenderedFrame:
        """Render at camera-to-world pose `c2w`; `nthreads` for the ray caster (0: all)."""
        h, w = self.intr.height, self.intr.width
        t32, hit, attr, prim = self._cast(c2w, nthreads)
        tri_img = np.full(h * w, -1, np.int64)
        tri_img[self.index] = np.where(hit, prim, -1)
        nx, ny, nz = _camera_normals(c2w[:3, :3], attr)
        col = _tone(self._radiance(t32, hit, attr, nx, ny, nz))
        image = np.zeros((h * w, 3), np.float32)
        image[self.index] = col.T
        depth = np.zeros(h * w, np.float64)
        depth[self.index] = t32.astype(np.float64) * self.ray_z
        nrm_img = None
        if normals:
            nrm_img = np.zeros((h * w, 3), np.float32)
            cam_n = np.stack([nx, ny, nz], axis=1)
            cam_n[~hit] = 0.0
            nrm_img[self.index] = cam_n
            nrm_img = nrm_img.reshape(h, w, 3)
        return RenderedFrame(image=image.reshape(h, w, 3), depth_mm=depth.reshape(h, w),
                             normals=nrm_img, triangles=tri_img.reshape(h, w))

    def _cast(self, c2w: np.ndarray, nthreads: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ray parameter t of the hit (0: none), hit, (5, P) interpolated ℓ, arc, world normal,
        triangle hit (0 where none)) of every in-view pixel's ray at pose `c2w`."""
        n = len(self.index)
        rot, origin = c2w[:3, :3], c2w[:3, 3]
        rays6 = np.empty((n, 6), np.float32)  # per call: render() may run in several threads
        rays6[:, :3] = origin
        rx, ry, rz = self._rays64
        for i in range(3):  # world directions R·ray, same lengths as the camera rays
            rays6[:, 3 + i] = rot[i, 0] * rx + rot[i, 1] * ry + rot[i, 2] * rz
        out = self.scene.cast_rays(o3d.core.Tensor(rays6), nthreads=nthreads)
        t32 = out["t_hit"].numpy()
        hit = np.isfinite(t32)
        t32 = np.where(hit, t32, 0.0).astype(np.float32)
        prim = np.where(hit, out["primitive_ids"].numpy(), 0).astype(np.int64)
        bary = out["primitive_uvs"].numpy()
        w1 = bary[:, 0:1]
        w2 = bary[:, 1:2]
        tri = np.take(self.tris, prim, axis=1)  # (3, P)
        attr = np.take(self.attrs, tri[0], axis=0) * (1.0 - w1 - w2)
        attr += np.take(self.attrs, tri[1], axis=0) * w1
        attr += np.take(self.attrs, tri[2], axis=0) * w2
        return t32, hit, np.ascontiguousarray(attr.T), prim  # attr (5, P): ℓ, arc, normal

    def _radiance(self, t32: np.ndarray, hit: np.ndarray, attr: np.ndarray, nx: np.ndarray,
                  ny: np.ndarray, nz: np.ndarray) -> np.ndarray:
        """(3, P) radiance of the hits: albedo × (Lambert + ambient)/d², plus the highlight."""
        n = len(self.index)
        rx, ry, rz = self._rays32
        cos = np.clip(-(nx * rx + ny * ry + nz * rz) / self.ray_len, 0.0, 1.0)
        dist = np.maximum(t32 * self.ray_len, 1e-3)
        footprint = dist * self.pixel_angle / np.maximum(cos, FOOTPRINT_MIN_COS)
        albedo = self.texture.albedo(self._as2d(attr[0]), self._as2d(attr[1]),
                                     self._as2d(footprint)).reshape(3, -1)[:, :n]
        irr = LIGHT_MM2 * cos / (dist * dist)
        radiance = albedo * (irr + (LIGHT_MM2 * AMBIENT) / (dist * dist))
        if self.specular > 0:
            c2 = cos * cos
            c8 = c2 * c2
            c8 *= c8
            c32 = c8 * c8
            c32 *= c32
            radiance += self.specular * irr * c32 * c8  # cos^40 (SPECULAR_EXPONENT)
        radiance[:, ~hit] = 0.0
        return radiance


def _camera_normals(rot: np.ndarray, attr: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The interpolated world normals (attr rows 2–4) rotated to the camera frame (Rᵀ n), unit."""
    r32 = rot.astype(np.float32)
    nx, ny, nz = (r32[0, i] * attr[2] + r32[1, i] * attr[3] + r32[2, i] * attr[4]
                  for i in range(3))
    inv_n = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
    nx *= inv_n
    ny *= inv_n
    nz *= inv_n
    return nx, ny, nz


def _tone(radiance: np.ndarray) -> np.ndarray:
    """Soft-saturating exposure curve, display gamma and black level (float32 in [0, 1])."""
    y = cv2.pow(1.0 - cv2.exp(-radiance), GAMMA)
    y -= BLACK_LEVEL
    y *= 1.0 / (1.0 - BLACK_LEVEL)
    return np.maximum(y, 0.0, out=y)
