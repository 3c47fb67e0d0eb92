"""Omnidirectional → pinhole undistortion with precomputed remap tables.

The pinhole camera shares the omni camera's frame (same optical axis, +z forward), so a pixel's
z-depth is unchanged by the remap. Its principal point is the image centre and its focal length
the smallest one whose whole view stays inside the valid source image (inside the frame and off
the scope's black corner mask).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from endomd_batch.data.c3vd import DEPTH_CODE_CLIPPED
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
    # int16 (4·H, W, 2) source (x, y) of each target pixel's 2×2 block: the floor neighbour,
    # then +x, +y, +xy (clipped to the last row/column, as a replicated border); (-1, -1), which
    # reads as code 0 (invalid), where the target pixel is not `inside`
    depth_block_xy: np.ndarray
    depth_weights: np.ndarray  # float32 (4, H, W): the block members' bilinear weights
    # intp (H, W): index into the flattened (4, H, W) block of the member nearest the source
    # position (np.rint's choice)
    depth_nearest: np.ndarray
    inside: np.ndarray  # bool (H, W): target pixels whose source lies in the valid region


def _mirrored(quadrant: np.ndarray, n_left: int, n_top: int, negate_x: bool, negate_y: bool):
    """The full grid from its bottom-right quadrant: column W−1−u mirrors column u, row H−1−v
    row v; a mirrored value is negated where told."""
    top = quadrant[::-1][:n_top]
    right = np.concatenate([-top if negate_y else top, quadrant])
    left = right[:, ::-1][:, :n_left]
    return np.concatenate([-left if negate_x else left, right], axis=1)


def _source_grid(omni: OmniIntrinsics, pin: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source coordinates (su, sv) and validity of every target pixel.

    For a centred pinhole (fit_pinhole's), pixel (W−1−u, v)'s ray is pixel (u, v)'s with x
    negated (exactly: u − cx negates exactly), and the omni projection is radial until its
    stretch and centre: one quadrant is projected with the stretch and centre left out, mirrored,
    and then stretched as `omni.project` does, to the same bits as projecting every pixel at a
    quarter of the work (build_remap is a fixed cost of every sequence).
    """
    W, H = pin.width, pin.height
    if (pin.cx, pin.cy) != ((W - 1) / 2.0, (H - 1) / 2.0):
        u, v = _target_pixels(W, H, border_only=False)
        return _source_coords(omni, pin, u, v)
    u0, v0 = W // 2, H // 2  # the first column (row) at or right of (below) the centre
    vv, uu = np.meshgrid(np.arange(v0, H, dtype=np.float64), np.arange(u0, W, dtype=np.float64),
                         indexing="ij")
    radial = replace(omni, cx=0.0, cy=0.0, c=1.0, d=0.0, e=0.0)  # project then returns q
    qx, qy, ok = _source_coords(radial, pin, uu, vv)
    qx = _mirrored(qx, u0, v0, negate_x=True, negate_y=False)
    qy = _mirrored(qy, u0, v0, negate_x=False, negate_y=True)
    ok = _mirrored(ok, u0, v0, negate_x=False, negate_y=False)
    A = omni.stretch
    return A[0, 0] * qx + A[0, 1] * qy + omni.cx, A[1, 0] * qx + A[1, 1] * qy + omni.cy, ok


def build_remap(
    omni: OmniIntrinsics,
    pinhole: Camera,
    valid_src: np.ndarray | None = None,
) -> RemapTables:
    su, sv, ok = _source_grid(omni, pinhole)
    inside = _inside(omni, su, sv, ok, valid_src, margin=0.0)
    # Halve the source (Gaussian pyramid) while it stays at least as dense as the target near
    # the centre, where the omni image is sampled most densely: the low-pass removes the
    # aliasing a plain bilinear remap of a 2–3× larger image would have, and is cheap.
    levels = int(np.floor(np.log2(max(omni.a0 / pinhole.fx, 1.0))))
    prescale = 0.5**levels
    # cv2.pyrDown keeps source pixel 2x at x: coordinates simply scale. Target pixels outside
    # the valid region sample far outside the image, so the remap's border value (0) blanks them
    map_x = np.where(inside, su * prescale, -16.0).astype(np.float32)
    map_y = np.where(inside, sv * prescale, -16.0).astype(np.float32)
    block, weights, nearest = _depth_tables(su, sv, inside, omni.width, omni.height)
    return RemapTables(
        pinhole=pinhole,
        source_size=(omni.width, omni.height),
        rgb_prescale=prescale,
        rgb_map_x=map_x,
        rgb_map_y=map_y,
        depth_block_xy=block,
        depth_weights=weights,
        depth_nearest=nearest,
        inside=inside,
    )


def _depth_tables(su: np.ndarray, sv: np.ndarray, inside: np.ndarray, width: int, height: int):
    """The 2×2 source block of every target pixel, its bilinear weights and its nearest member.

    An `inside` pixel's source lies in [0, W−1]×[0, H−1], so its floor neighbour is in the image.
    """
    su = np.where(inside, su, 0.0)
    sv = np.where(inside, sv, 0.0)
    fx, fy = np.floor(su), np.floor(sv)
    ax, ay = (su - fx).astype(np.float32), (sv - fy).astype(np.float32)
    x0, y0 = fx.astype(np.int16), fy.astype(np.int16)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    block = np.empty((4,) + su.shape + (2,), np.int16)
    for k, (x, y) in enumerate(((x0, y0), (x1, y0), (x0, y1), (x1, y1))):
        block[k, ..., 0], block[k, ..., 1] = x, y
    block[:, ~inside] = -1
    bx, by = 1 - ax, 1 - ay
    weights = np.stack([bx * by, ax * by, bx * ay, ax * ay])
    member = (np.rint(su) > fx).astype(np.intp) + 2 * (np.rint(sv) > fy)
    nearest = member * su.size + np.arange(su.size).reshape(su.shape)
    return block.reshape(-1, su.shape[1], 2), weights, nearest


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


def remap_depth(code: np.ndarray, tables: RemapTables, edge_rel_tol: float,
                mm_per_code: float) -> tuple[np.ndarray, np.ndarray]:
    """Undistort a C3VD depth code image (uint16; 0 and 65535 invalid, z = code · mm_per_code)
    to z-depth in mm (float32, 0 where invalid) and its validity, without blending across
    depth edges.

    Where all 4 source neighbours are valid and agree within `edge_rel_tol` (relative to the
    smallest), bilinear interpolation with exact weights (the tables'; cv2.remap would round
    them to 1/32 px); otherwise the nearest sample if it is valid; else invalid. The scale is
    linear, so the tests run on the codes. Everything is done at the target's resolution from
    one nearest-neighbour gather of every target pixel's 2×2 block; no full-resolution image is
    made.
    """
    t = tables
    h, w = t.inside.shape
    b = cv2.remap(code, t.depth_block_xy, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0).reshape(4, h, w)
    lo = np.minimum.reduce(b, axis=0)
    hi = np.maximum.reduce(b, axis=0)
    # (hi − lo) ≤ tol·lo as hi ≤ (1 + tol)·lo: one product fewer
    smooth = (lo > 0) & (hi < DEPTH_CODE_CLIPPED) & (hi <= lo * np.float32(1.0 + edge_rel_tol))
    bilinear = np.einsum("kij,kij->ij", b, t.depth_weights)
    nearest = np.take(b.reshape(-1), t.depth_nearest)
    near_ok = (nearest > 0) & (nearest < DEPTH_CODE_CLIPPED)
    out = np.where(smooth, bilinear, np.where(near_ok, nearest, np.float32(0.0)))
    out *= np.float32(mm_per_code)
    return out, smooth | near_ok


def corner_mask(rgb_samples: list[np.ndarray], threshold: int) -> np.ndarray:
    """Valid-source mask: pixels brighter than `threshold` in at least one sampled frame.

    The scope's octagonal black corners stay black in every frame; morphological closing fills
    dark specks inside the view (dark lumen) so only the border region is excluded.
    """
    # the brightest of the frames per channel, then of the channels (img.max(axis=2) is ~30×
    # slower than splitting the channels once)
    frames_peak = rgb_samples[0].copy()
    for img in rgb_samples[1:]:
        cv2.max(frames_peak, img, dst=frames_peak)
    peak = np.zeros(frames_peak.shape[:2], np.uint8)
    for channel in cv2.split(frames_peak):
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
