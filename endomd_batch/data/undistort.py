"""Omnidirectional → pinhole undistortion with precomputed remap tables.

The pinhole camera shares the omni camera's frame (same optical axis, +z forward), so a pixel's
z-depth is unchanged by the remap. Its principal point is the image centre and its focal length
the smallest one whose whole view stays inside the valid source image (inside the frame and off
the scope's black corner mask).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endomd_batch.data.omni import OmniIntrinsics, project
from endomd_batch.errors import InputError
from endomd_batch.geometry import pinhole as pinhole_model
from endomd_batch.geometry.camera import Camera

# fit_pinhole bisects the focal length (px) between 64 × the image's larger side (a view under
# 1° wide: surely inside the valid source) and almost zero; 60 halvings shrink that interval to
# about float64 resolution.
_NARROWEST_FOCAL_PER_PX = 64.0
_WIDEST_FOCAL_PX = 1e-3
_BISECTION_STEPS = 60


def _target_pixels(width: int, height: int, border_only: bool) -> tuple[np.ndarray, np.ndarray]:
    if border_only:
        us = np.arange(width, dtype=np.float64)
        vs = np.arange(height, dtype=np.float64)
        u = np.concatenate([us, us, np.zeros(height), np.full(height, width - 1.0)])
        v = np.concatenate([np.zeros(width), np.full(width, height - 1.0), vs, vs])
        return u, v
    vv, uu = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                         indexing="ij")
    return uu, vv


def _source_coords(omni: OmniIntrinsics, pin: Camera, u: np.ndarray, v: np.ndarray):
    return project(omni, pinhole_model.rays(u, v, pin.fx, pin.fy, pin.cx, pin.cy))


def _inside(omni: OmniIntrinsics, su, sv, ok, valid_src: np.ndarray | None, margin: float):
    inside = ok & (su >= margin) & (sv >= margin)
    inside &= (su <= omni.width - 1 - margin) & (sv <= omni.height - 1 - margin)
    if valid_src is not None:
        iu = np.clip(np.rint(su), 0, omni.width - 1).astype(np.intp)
        iv = np.clip(np.rint(sv), 0, omni.height - 1).astype(np.intp)
        inside &= valid_src[iv, iu]
    return inside


def fit_pinhole(
    omni: OmniIntrinsics,
    width: int,
    height: int,
    valid_src: np.ndarray | None = None,
    margin_px: float = 1.0,
) -> Camera:
    """The widest centred pinhole at width×height whose border maps inside the valid source."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    u, v = _target_pixels(width, height, border_only=True)

    def fits(f: float) -> bool:
        pin = Camera(width, height, f, f, cx, cy)
        su, sv, ok = _source_coords(omni, pin, u, v)
        return bool(_inside(omni, su, sv, ok, valid_src, margin_px).all())

    hi = float(max(width, height)) * _NARROWEST_FOCAL_PER_PX
    if not fits(hi):
        raise InputError(
            "the valid image region is too small to fit a pinhole view (check the intrinsics "
            "and the corner mask)"
        )
    lo = _WIDEST_FOCAL_PX
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return Camera(width, height, hi, hi, cx, cy)


@dataclass(frozen=True)
class RemapTables:
    """Everything needed to undistort one frame, computed once per sequence."""

    pinhole: Camera  # the undistorted view
    source_size: tuple[int, int]  # (width, height) of the source frames
    rgb_prescale: float  # source RGB is reduced by this (pyrDown, a power of 2) before the remap
    rgb_map_x: np.ndarray  # float32 (H, W): coordinates in the pre-scaled source
    rgb_map_y: np.ndarray
    depth_map_x: np.ndarray  # float32 (H, W): source coordinates (bilinear sampling)
    depth_map_y: np.ndarray
    # int16 (4·H, W, 2) source (x, y) of each target pixel's 2×2 block: the floor neighbour,
    # then +x, +y, +xy (clipped to the last row/column, as a replicated border); and whether
    # the block may be used (floor neighbour inside the source, target pixel `inside`)
    depth_block_xy: np.ndarray
    depth_block_ok: np.ndarray  # bool (H, W)
    depth_round_xy: np.ndarray  # int16 (H, W, 2): nearest source sample, -1 outside / not inside
    inside: np.ndarray  # bool (H, W): target pixels whose source lies in the valid region


def build_remap(
    omni: OmniIntrinsics,
    pinhole: Camera,
    valid_src: np.ndarray | None = None,
) -> RemapTables:
    u, v = _target_pixels(pinhole.width, pinhole.height, border_only=False)
    su, sv, ok = _source_coords(omni, pinhole, u, v)
    inside = _inside(omni, su, sv, ok, valid_src, margin=0.0)
    su = np.where(ok, su, -1.0)
    sv = np.where(ok, sv, -1.0)
    # Halve the source (Gaussian pyramid) while it stays at least as dense as the target near
    # the centre, where the omni image is sampled most densely: the low-pass removes the
    # aliasing a plain bilinear remap of a 2–3× larger image would have, and is cheap.
    levels = int(np.floor(np.log2(max(omni.a0 / pinhole.fx, 1.0))))
    prescale = 0.5**levels
    # cv2.pyrDown keeps source pixel 2x at x: coordinates simply scale. Target pixels outside
    # the valid region sample far outside the image, so the remap's border value (0) blanks them
    map_x = np.where(inside, su * prescale, -16.0).astype(np.float32)
    map_y = np.where(inside, sv * prescale, -16.0).astype(np.float32)
    W, H = omni.width, omni.height
    fx = np.clip(np.floor(su), -1, W - 1).astype(np.int16)
    fy = np.clip(np.floor(sv), -1, H - 1).astype(np.int16)
    x1 = np.minimum(fx + 1, W - 1).astype(np.int16)
    y1 = np.minimum(fy + 1, H - 1).astype(np.int16)
    block = np.concatenate([np.stack(c, axis=-1) for c in ((fx, fy), (x1, fy), (fx, y1), (x1, y1))])
    rx = np.where(inside, np.clip(np.rint(su), -1, W - 1), -1).astype(np.int16)
    ry = np.where(inside, np.clip(np.rint(sv), -1, H - 1), -1).astype(np.int16)
    return RemapTables(
        pinhole=pinhole,
        source_size=(W, H),
        rgb_prescale=prescale,
        rgb_map_x=map_x,
        rgb_map_y=map_y,
        depth_map_x=su.astype(np.float32),
        depth_map_y=sv.astype(np.float32),
        depth_block_xy=np.ascontiguousarray(block),
        depth_block_ok=(fx >= 0) & (fy >= 0) & inside,
        depth_round_xy=np.stack([rx, ry], axis=-1),
        inside=inside,
    )


def remap_rgb(rgb: np.ndarray, tables: RemapTables) -> np.ndarray:
    src = rgb
    s = tables.rgb_prescale
    while s < 1.0:
        src = cv2.pyrDown(src)
        s *= 2.0
    # pixels outside `inside` sample far off the image: 0
    return cv2.remap(
        src, tables.rgb_map_x, tables.rgb_map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )


def remap_depth(
    z_mm: np.ndarray, tables: RemapTables, edge_rel_tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """Undistort z-depth (float32 mm, 0 where invalid) without blending across depth edges.

    Where all 4 source neighbours are valid and agree within `edge_rel_tol` (relative to the
    smallest), bilinear interpolation; otherwise the nearest sample if it is valid; else
    invalid. Everything is sampled at the target's resolution: one nearest-neighbour gather of
    every target pixel's 2×2 source block gives the block's minimum, maximum and validity (a
    valid depth is > 0), a second the nearest sample; the bilinear value is cv2.remap's
    (OpenCV's 1/32-px weights). No full-resolution image is made besides `z_mm` itself.
    """
    t = tables
    h, w = t.inside.shape

    def at(xy: np.ndarray) -> np.ndarray:
        return cv2.remap(z_mm, xy, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    b = at(t.depth_block_xy).reshape(4, h, w)
    lo = np.minimum(np.minimum(b[0], b[1]), np.minimum(b[2], b[3]))
    hi = np.maximum(np.maximum(b[0], b[1]), np.maximum(b[2], b[3]))
    smooth = t.depth_block_ok & (lo > 0) & ((hi - lo) <= np.float32(edge_rel_tol) * lo)
    bilinear = cv2.remap(z_mm, t.depth_map_x, t.depth_map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    nearest = at(t.depth_round_xy)  # 0 where invalid or not `inside`
    ok = smooth | (nearest > 0)
    return np.where(smooth, bilinear, nearest), ok


def corner_mask(rgb_samples: list[np.ndarray], threshold: int) -> np.ndarray:
    """Valid-source mask: pixels brighter than `threshold` in at least one sampled frame.

    The scope's octagonal black corners stay black in every frame; morphological closing fills
    dark specks inside the view (dark lumen) so only the border region is excluded.
    """
    peak = np.zeros(rgb_samples[0].shape[:2], np.uint8)
    for img in rgb_samples:
        for channel in cv2.split(img):  # img.max(axis=2) is ~30× slower
            cv2.max(peak, channel, dst=peak)
    mask = (peak > threshold).astype(np.uint8)
    # keep the connected region containing the centre, filled
    n, labels = cv2.connectedComponents(mask)
    h, w = mask.shape
    centre_label = labels[h // 2, w // 2]
    if n > 1 and centre_label > 0:
        mask = (labels == centre_label).astype(np.uint8)
    # fill holes: flood the background from the image border
    inv = (1 - mask).astype(np.uint8)
    nb, bl = cv2.connectedComponents(inv)
    touches_border = np.zeros(nb, bool)
    touches_border[np.concatenate([bl[0], bl[-1], bl[:, 0], bl[:, -1]])] = True
    holes = (inv == 1) & ~touches_border[bl]
    mask[holes] = 1
    return mask.astype(bool)
