"""Camera-attached lens degradations: water drops, debris blobs, water-flush intervals.

Drops and debris sit on the lens, so they live in image coordinates of the distorted omni frame:
they persist, drift slowly, change shape a little, vanish now and then (and a flush may wash
them away or leave new ones) — like real lens contamination. Positions and sizes are in image
heights, so a spec gives the same contamination at any resolution.

Every lens effect changes pixels only inside its own support, and that support is the transient
ground-truth mask; flushes wash out whole frames and are labelled per frame instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from endomd_batch.data.synth.lens_depth import LENS_DEPTH_MM, corrupt_under
from endomd_batch.data.synth.noise import SmoothNoise1D, smoothstep
from endomd_batch.data.synth.spec import FLUSH_GAP_MIN, FLUSH_LEAD_MIN, FLUSH_TAIL_MIN

# drops: refraction (−: magnifying), blur, brightness of the rim and highlight
DROP_REFRACTION = 0.75
DROP_BLUR = 0.12  # Gaussian σ as a fraction of the drop radius
DROP_RIM = 0.55
DROP_HIGHLIGHT = 0.7
DROP_WASH_PROB = 0.5  # a flush replaces a drop by a new one with this probability
DEBRIS_WASH_PROB = 0.3
DEBRIS_PALETTE = np.array([[0.42, 0.30, 0.12], [0.52, 0.44, 0.18], [0.30, 0.20, 0.10],
                           [0.55, 0.36, 0.20]], np.float32)  # display RGB of fecal debris
MIN_LIFETIME = 15
MAX_GAP = 30
# a flush frame keeps at most this much of the (blurred, warped) scene
FLUSH_HAZE_MIN = 0.88
FLUSH_HAZE = np.array([1.0, 0.90, 0.86], np.float32)  # the lamp's light scattered by water


def plan_flushes(rng: np.random.Generator, frames: int, count: int, length: int
                 ) -> list[tuple[int, int]]:
    """`count` intervals [start, stop) of `length` frames, with clean frames around each."""
    if count == 0:
        return []
    free = frames - count * length - FLUSH_LEAD_MIN - (count - 1) * FLUSH_GAP_MIN - FLUSH_TAIL_MIN
    if free < 0:
        raise ValueError("not enough frames for the flush intervals")
    share = rng.dirichlet([2.0] + [1.0] * count)  # lead-in gets the larger share
    slack = np.floor(share * free).astype(int)
    out = []
    start = FLUSH_LEAD_MIN + slack[0]
    for i in range(count):
        out.append((int(start), int(start + length)))
        start += length + FLUSH_GAP_MIN + slack[i + 1]
    return out


def flush_envelope(intervals: list[tuple[int, int]], frames: int) -> np.ndarray:
    """(frames,) wash-out strength: 0 on clean frames, ≥ FLUSH_HAZE_MIN inside an interval."""
    env = np.zeros(frames, np.float32)
    for start, stop in intervals:
        k = np.arange(stop - start)
        env[start:stop] = FLUSH_HAZE_MIN + (1.0 - FLUSH_HAZE_MIN) * np.sin(
            np.pi * (k + 0.5) / (stop - start))
    return env


@dataclass
class Blob:
    """One drop or debris instance on the lens, alive on frames [start, stop)."""

    kind: str  # "drop" or "debris"; "refract" (ball-lens drop) or "film": see lens_artefacts
    start: int
    stop: int
    centre: np.ndarray  # (stop-start, 2) offset from the image centre, image heights
    radius: float  # image heights
    harmonics: np.ndarray  # (K,) relative amplitudes of the outline's cos(kφ) terms, k = 2…
    phases: np.ndarray  # (stop-start, K)
    colour: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    pattern: np.ndarray | None = None  # small lattice for the debris surface
    strength: float = 0.0  # a film's haze
    depth_mode: str = "model"  # what the depth shows under it with depth corruption on

    def active(self, frame: int) -> bool:
        return self.start <= frame < self.stop


def plan_contamination(rng: np.random.Generator, frames: int, kind: str, count: int,
                       radius: float, drift: float, lifetime: float, aspect: float,
                       flushes: list[tuple[int, int]],
                       radius_range: tuple[float, float] | None = None) -> list[Blob]:
    """All drop (or debris) instances of a sequence: `count` slots, each a chain of instances."""
    blobs: list[Blob] = []
    wash = DEBRIS_WASH_PROB if kind == "debris" else DROP_WASH_PROB
    for slot_rng in rng.spawn(count):
        start = 0
        while start < frames:
            life = max(MIN_LIFETIME, int(slot_rng.exponential(lifetime)))
            stop = start + life
            nxt = stop + int(slot_rng.integers(0, MAX_GAP + 1))
            for _, fe in flushes:
                if start < fe < stop and slot_rng.random() < wash:
                    stop = nxt = fe
                    break
            stop = min(stop, frames)
            blobs.append(make_blob(slot_rng, kind, start, stop, radius, drift, aspect,
                                   radius_range))
            start = nxt
    return blobs


def blob_radius(rng: np.random.Generator, radius: float,
                radius_range: tuple[float, float] | None) -> float:
    """A blob's radius (image heights): log-uniform in `radius_range`, else in 0.6…1.5 × `radius`
    (one uniform draw either way)."""
    if radius_range is None:
        return radius * float(np.exp(rng.uniform(np.log(0.6), np.log(1.5))))
    return float(np.exp(rng.uniform(np.log(radius_range[0]), np.log(radius_range[1]))))


def make_blob(rng: np.random.Generator, kind: str, start: int, stop: int, radius: float,
              drift: float, aspect: float, radius_range: tuple[float, float] | None = None
              ) -> Blob:
    n = stop - start
    r = blob_radius(rng, radius, radius_range)
    if kind != "debris":
        k = np.arange(2, 5)
        harm = rng.uniform(0.0, 0.08, len(k)) / np.sqrt(k - 1)
    else:
        k = np.arange(2, 8)
        harm = rng.uniform(0.05, 0.22, len(k)) / np.sqrt(k - 1)
    phase0 = rng.uniform(0.0, 2.0 * np.pi, len(k))
    spin = rng.normal(0.0, 0.01, len(k))
    phases = phase0 + np.outer(np.arange(n), spin)
    # keep the centre inside the octagonal view, a little away from its border
    xmax, ymax = 0.5 * aspect - 0.6 * r - 0.05, 0.5 - 0.6 * r - 0.05
    pos = np.array([rng.uniform(-xmax, xmax), rng.uniform(-ymax, ymax)])
    heading = SmoothNoise1D(rng, 30.0, 200.0, 3)
    psi0 = rng.uniform(0.0, 2.0 * np.pi)
    speed = drift * rng.uniform(0.3, 1.0)
    centre = np.empty((n, 2))
    for i in range(n):
        centre[i] = pos
        psi = psi0 + 1.5 * heading(float(i))
        pos = pos + speed * np.array([np.cos(psi), np.sin(psi)])
        for d, lim in ((0, xmax), (1, ymax)):  # reflect at the bounds
            if abs(pos[d]) > lim:
                pos[d] = np.sign(pos[d]) * (2 * lim - abs(pos[d]))
    colour = DEBRIS_PALETTE[rng.integers(len(DEBRIS_PALETTE))] * rng.uniform(0.8, 1.15)
    pattern = rng.standard_normal((9, 9)).astype(np.float32) if kind == "debris" else None
    return Blob(kind=kind, start=start, stop=stop, centre=centre, radius=r, harmonics=harm,
                phases=phases, colour=colour.astype(np.float32), pattern=pattern)


@dataclass
class LensResult:
    image: np.ndarray  # (H, W, 3) float32
    depth_mm: np.ndarray  # (H, W) float64
    drop_mask: np.ndarray  # (H, W) bool
    debris_mask: np.ndarray  # (H, W) bool


def blob_geometry(blob: Blob, frame: int, width: int, height: int):
    """Pixel box and the per-pixel outline coordinates of a blob at a frame, or None if unseen."""
    i = frame - blob.start
    cu = (width - 1) / 2.0 + blob.centre[i, 0] * height
    cv = (height - 1) / 2.0 + blob.centre[i, 1] * height
    r_px = blob.radius * height
    reach = r_px * (1.0 + blob.harmonics.sum()) + 2.0
    u0, u1 = max(int(np.floor(cu - reach)), 0), min(int(np.ceil(cu + reach)) + 1, width)
    v0, v1 = max(int(np.floor(cv - reach)), 0), min(int(np.ceil(cv + reach)) + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    dx = (np.arange(u0, u1, dtype=np.float32) - cu)[None, :]
    dy = (np.arange(v0, v1, dtype=np.float32) - cv)[:, None]
    dx, dy = np.broadcast_arrays(dx, dy)
    phi = np.arctan2(dy, dx)
    k = np.arange(2, 2 + len(blob.harmonics))
    outline = 1.0 + (blob.harmonics[:, None, None]
                     * np.cos(k[:, None, None] * phi + blob.phases[i][:, None, None])).sum(0)
    r_bound = (r_px * outline).astype(np.float32)
    rho = np.hypot(dx, dy) / r_bound
    edge = max(1.0, 0.1 * r_px)
    alpha = smoothstep((1.0 - rho) * r_bound / edge).astype(np.float32)
    return (v0, v1, u0, u1), cu, cv, dx, dy, phi, rho, r_bound, alpha


def apply_lens(image: np.ndarray, depth: np.ndarray, blobs: list[Blob], frame: int,
               view: np.ndarray, corrupt_depth: bool,
               depth_noise: np.ndarray | None = None) -> LensResult:
    """Composite every drop and debris blob alive at `frame` over `image` (drops first, debris
    on top); other kinds are left to `lens_artefacts.apply_more_lens`."""
    h, w = image.shape[:2]
    img = image.copy()
    dep = depth.copy()
    masks = {"drop": np.zeros((h, w), bool), "debris": np.zeros((h, w), bool)}
    for kind in ("drop", "debris"):
        for blob in blobs:
            if blob.kind != kind or not blob.active(frame):
                continue
            geo = blob_geometry(blob, frame, w, h)
            if geo is None:
                continue
            (v0, v1, u0, u1), cu, cv, dx, dy, phi, rho, r_bound, alpha = geo
            inside = rho < 1.0
            if not inside.any():
                continue
            if kind == "drop":
                col, src = _drop_colour(img, blob, cu, cv, dx, dy, phi, rho, w, h)
                if corrupt_depth:
                    seen = cv2.remap(depth.astype(np.float32), src[0], src[1], cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_REPLICATE)
                    corrupt_under(dep[v0:v1, u0:u1], inside, blob.depth_mode, seen, rho,
                                  depth_noise, (v0, v1, u0, u1))
            else:
                col = _debris_colour(blob, dx, dy, rho, r_bound)
                if corrupt_depth:
                    corrupt_under(dep[v0:v1, u0:u1], inside, blob.depth_mode, LENS_DEPTH_MM, rho,
                                  depth_noise, (v0, v1, u0, u1))
            patch = img[v0:v1, u0:u1]
            a = alpha[..., None]
            patch[:] = patch * (1.0 - a) + col * a
            masks[kind][v0:v1, u0:u1] |= inside
    drop = masks["drop"] & view
    debris = masks["debris"] & view
    return LensResult(image=img, depth_mm=dep, drop_mask=drop, debris_mask=debris)


def _drop_colour(img, blob, cu, cv, dx, dy, phi, rho, w, h):
    """What the drop shows: a magnified, blurred view of the scene behind it, a dark band
    inside the outline, a bright rim and a highlight of the lamp."""
    cap = np.sqrt(np.clip(1.0 - rho * rho, 0.0, 1.0))
    scale = 1.0 - DROP_REFRACTION * cap
    map_x = (cu + dx * scale).astype(np.float32)
    map_y = (cv + dy * scale).astype(np.float32)
    seen = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    sigma = DROP_BLUR * blob.radius * h + 0.3
    seen = cv2.GaussianBlur(seen, (0, 0), sigma)
    # the lamp sits at the lens centre: rim and highlight face it
    toward = np.arctan2((h - 1) / 2.0 - cv, (w - 1) / 2.0 - cu)
    facing = 0.55 + 0.45 * np.cos(phi - toward)
    band = 1.0 - 0.35 * np.exp(-(((rho - 0.78) / 0.09) ** 2))
    rim = DROP_RIM * np.exp(-(((rho - 0.94) / 0.05) ** 2)) * facing
    qx, qy = dx / (blob.radius * h), dy / (blob.radius * h)
    hx, hy = 0.35 * np.cos(toward), 0.35 * np.sin(toward)
    spot = DROP_HIGHLIGHT * np.exp(-((qx - hx) ** 2 + (qy - hy) ** 2) / (2 * 0.1**2))
    col = (seen * 1.06 + 0.03) * band[..., None] + (rim + spot)[..., None]
    return np.clip(col, 0.0, 1.0).astype(np.float32), (map_x, map_y)


def _debris_colour(blob, dx, dy, rho, r_bound):
    """Opaque, out-of-focus debris: a mottled brown surface lit from the lens, darker rim."""
    r_px = r_bound.mean()
    mx = (4.0 + 3.5 * dx / r_px).astype(np.float32)
    my = (4.0 + 3.5 * dy / r_px).astype(np.float32)
    tex = cv2.remap(blob.pattern, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    shade = 0.65 + 0.35 * np.sqrt(np.clip(1.0 - rho * rho, 0.0, 1.0)) + 0.12 * tex
    col = blob.colour[None, None, :] * shade[..., None]
    return np.clip(col, 0.0, 1.0).astype(np.float32)


def apply_flush(image: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Wash a frame out: the scene blurred and swirled by the jet, under a bright water haze."""
    h, w = image.shape[:2]
    sigma = 0.04 * h + 0.5
    blurred = cv2.GaussianBlur(image, (0, 0), sigma)
    amp = 0.08 * h
    gx = _smooth_field(rng, h, w, 5) * amp
    gy = _smooth_field(rng, h, w, 5) * amp
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    swirled = cv2.remap(blurred, xx + gx, yy + gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    bright = 0.86 + 0.05 * _smooth_field(rng, h, w, 4) + 0.03 * _smooth_field(rng, h, w, 12)
    haze = FLUSH_HAZE[None, None, :] * bright[..., None]
    out = (1.0 - strength) * swirled + strength * haze
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _smooth_field(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    grid = rng.standard_normal((cells + 1, int(cells * w / h) + 2)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
