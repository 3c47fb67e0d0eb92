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


@dataclass(frozen=True)
class Pinhole:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )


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


def _source_coords(omni: OmniIntrinsics, pin: Pinhole, u: np.ndarray, v: np.ndarray):
    rays = np.stack([(u - pin.cx) / pin.fx, (v - pin.cy) / pin.fy, np.ones_like(u)], axis=-1)
    return project(omni, rays)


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
) -> Pinhole:
    """The widest centred pinhole at width×height whose border maps inside the valid source."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    u, v = _target_pixels(width, height, border_only=True)

    def fits(f: float) -> bool:
        pin = Pinhole(width, height, f, f, cx, cy)
        su, sv, ok = _source_coords(omni, pin, u, v)
        return bool(_inside(omni, su, sv, ok, valid_src, margin_px).all())

    hi = float(max(width, height)) * 64.0  # a very narrow view: surely inside
    if not fits(hi):
        raise InputError(
            "the valid image region is too small to fit a pinhole view (check the intrinsics "
            "and the corner mask)"
        )
    lo = 1e-3
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return Pinhole(width, height, hi, hi, cx, cy)


@dataclass(frozen=True)
class RemapTables:
    """Everything needed to undistort one frame, computed once per sequence."""

    pinhole: Pinhole
    source_size: tuple[int, int]  # (width, height) of the source frames
    rgb_prescale: float  # source RGB is reduced by this (pyrDown, a power of 2) before the remap
    rgb_map_x: np.ndarray  # float32 (H, W): coordinates in the pre-scaled source
    rgb_map_y: np.ndarray
    depth_map_x: np.ndarray  # float32 (H, W): source coordinates (bilinear sampling)
    depth_map_y: np.ndarray
    depth_floor_x: np.ndarray  # float32 (H, W): integer-valued top-left neighbour
    depth_floor_y: np.ndarray
    depth_round_x: np.ndarray  # float32 (H, W): integer-valued nearest sample
    depth_round_y: np.ndarray
    inside: np.ndarray  # bool (H, W): target pixels whose source lies in the valid region


def build_remap(
    omni: OmniIntrinsics,
    pinhole: Pinhole,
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
    # cv2.pyrDown keeps source pixel 2x at x: coordinates simply scale
    map_x = (su * prescale).astype(np.float32)
    map_y = (sv * prescale).astype(np.float32)
    W, H = omni.width, omni.height
    f32 = np.float32
    return RemapTables(
        pinhole=pinhole,
        source_size=(W, H),
        rgb_prescale=prescale,
        rgb_map_x=map_x,
        rgb_map_y=map_y,
        depth_map_x=su.astype(f32),
        depth_map_y=sv.astype(f32),
        depth_floor_x=np.clip(np.floor(su), -1, W - 1).astype(f32),
        depth_floor_y=np.clip(np.floor(sv), -1, H - 1).astype(f32),
        depth_round_x=np.clip(np.rint(su), -1, W - 1).astype(f32),
        depth_round_y=np.clip(np.rint(sv), -1, H - 1).astype(f32),
        inside=inside,
    )


def remap_rgb(rgb: np.ndarray, tables: RemapTables) -> np.ndarray:
    src = rgb
    s = tables.rgb_prescale
    while s < 1.0:
        src = cv2.pyrDown(src)
        s *= 2.0
    out = cv2.remap(
        src, tables.rgb_map_x, tables.rgb_map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )
    out[~tables.inside] = 0
    return out


_KERNEL_2X2 = np.ones((2, 2), np.uint8)


def remap_depth(
    depth_mm: np.ndarray, valid: np.ndarray, tables: RemapTables, edge_rel_tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """Undistort z-depth without blending across depth edges.

    Where all 4 source neighbours are valid and agree within `edge_rel_tol` (relative to the
    smallest), bilinear interpolation; otherwise the nearest sample if it is valid; else
    invalid. The 2×2 minimum, maximum and all-valid test come from one erode/dilate of the
    source (anchor top-left) sampled at the top-left neighbour; all sampling is cv2.remap
    (nearest on integer coordinates is exact; bilinear weights are OpenCV's 1/32-px ones).
    """
    t = tables
    z = np.ascontiguousarray(depth_mm, dtype=np.float32)
    v8 = valid.astype(np.uint8)
    anchor = (0, 0)
    zmin = cv2.erode(np.where(valid, z, np.float32(np.inf)), _KERNEL_2X2, anchor=anchor,
                     borderType=cv2.BORDER_REPLICATE)
    zmax = cv2.dilate(z, _KERNEL_2X2, anchor=anchor, borderType=cv2.BORDER_REPLICATE)
    all_valid = cv2.erode(v8, _KERNEL_2X2, anchor=anchor, borderType=cv2.BORDER_REPLICATE)

    def at(img, mx, my, interp):
        return cv2.remap(img, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    nn = cv2.INTER_NEAREST
    lo = at(zmin, t.depth_floor_x, t.depth_floor_y, nn)
    hi = at(zmax, t.depth_floor_x, t.depth_floor_y, nn)
    smooth = (at(all_valid, t.depth_floor_x, t.depth_floor_y, nn) > 0) & (
        (hi - lo) <= np.float32(edge_rel_tol) * lo)
    bilinear = at(z, t.depth_map_x, t.depth_map_y, cv2.INTER_LINEAR)
    near_ok = at(v8, t.depth_round_x, t.depth_round_y, nn) > 0
    nearest = at(z, t.depth_round_x, t.depth_round_y, nn)
    ok = (smooth | near_ok) & t.inside
    out = np.where(smooth, bilinear, nearest)
    out[~ok] = 0.0
    return out.astype(np.float32, copy=False), ok


def corner_mask(rgb_samples: list[np.ndarray], threshold: int) -> np.ndarray:
    """Valid-source mask: pixels brighter than `threshold` in at least one sampled frame.

    The scope's octagonal black corners stay black in every frame; morphological closing fills
    dark specks inside the view (dark lumen) so only the border region is excluded.
    """
    peak = np.zeros(rgb_samples[0].shape[:2], np.uint8)
    for img in rgb_samples:
        np.maximum(peak, img.max(axis=2), out=peak)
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
    border_labels = set(np.unique(np.concatenate([bl[0], bl[-1], bl[:, 0], bl[:, -1]])))
    holes = (inv == 1) & ~np.isin(bl, list(border_labels))
    mask[holes] = 1
    return mask.astype(bool)
