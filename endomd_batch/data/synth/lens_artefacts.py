"""Harder lens artefacts than `degrade`'s drops and debris, each off by default.

- **Thin water films** (`film_count`): after a flush the window stays wet; where the water does not
  bead up it spreads into a thin film, a large smooth region with no visible outline. It defocuses
  the view a little (`film_blur`) and scatters the lamp's light back into the camera, a veil that
  lowers the contrast by `film_haze` (a few % to ~15 %). A flush re-wets the window rather than
  drying it, so a film stays from the first frame to the last.
- **Ball-lens drops** (`refracting_drop_count`, and the sliding and stuck drops): a sessile drop is
  a small positive lens. The scene it shows is magnified about its centre (`drop_magnification`)
  and, past the drop's focal length, inverted (`drop_inverted`), as through a ball lens; near the
  outline the surface is steep, so rays are bent out of the aperture (a dark band) and the lamp's
  light is totally internally reflected back (the bright meniscus ring facing the lamp).
- **Sliding drops** (`sliding_drop_count`): a drop too heavy for the window's adhesion slides at a
  steady `slide_speed` in one direction (`slide_direction_deg`, gravity in the image), drawn out
  along its path; it leaves the view and another enters from upstream. A flush may wash it away.
- **Stuck drops and debris** (`stuck_drop_count`, `stuck_debris_count`): dried mucus or a drop
  pinned in the window's recess stays at the same pixels from frame 0 to the last frame; a flush
  does not remove it.

Every one changes pixels only inside its own support, which goes into the ground-truth mask like
the drops' and debris'; with `depth_corruption` its depth follows `lens_depth`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endomd_batch.data.synth.degrade import (
    DROP_WASH_PROB,
    MAX_GAP,
    Blob,
    blob_geometry,
    blob_radius,
    make_blob,
    plan_contamination,
)
from endomd_batch.data.synth.lens_depth import (
    NOISE_REL,
    assign_depth_modes,
    corrupt_under,
    near_depth,
)
from endomd_batch.data.synth.noise import smoothstep
from endomd_batch.data.synth.spec import SynthSpec

# ball-lens drops
BALL_BLUR = 0.04  # Gaussian σ / drop radius: the magnified view is a little out of focus
BALL_GAIN = 1.05  # a drop gathers the lamp's light over its aperture: slightly brighter inside
BALL_BAND = 0.45  # depth of the dark band where the steep edge bends rays out of the aperture
BALL_RIM = 0.6  # brightness of the meniscus ring (total internal reflection of the lamp)
BALL_HIGHLIGHT = 0.5  # the lamp's specular reflection on the drop's cap
SLIDE_ELONGATION = 0.12  # cos 2φ outline term along the path: a sliding drop is drawn out
SLIDE_FRONT = 0.04  # cos 3φ term: its leading edge is fuller than its pinned tail
# films
FILM_EDGE = 0.45  # the film thins out over this share of its radius: no visible outline
FILM_VEIL = np.array([0.80, 0.72, 0.68], np.float32)  # the lamp's light scattered by the film
FILM_VEIL_MIX = 0.5  # the veil: half the local mean brightness, half scattered lamp light
FILM_VEIL_SIGMA = 0.1  # the local mean's Gaussian σ, image heights
FILM_DEPTH_BIAS = 1.0  # `model` depth × (1 − bias·haze): a hazier, brighter patch reads nearer
FILM_HOLE_WEIGHT = 0.5  # `holes`: the estimator fails where the film is thicker than this


def plan_more_lens(spec: SynthSpec, streams: list[np.random.Generator],
                   flushes: list[tuple[int, int]]) -> list[list[Blob]]:
    """The later artefact families, in a fixed order — stuck debris, ball-lens drops, sliding
    drops, stuck drops, films —, family k from `streams[k]` (empty where switched off)."""
    aspect, n, rr = spec.width / spec.height, spec.frames, spec.artefact_radius_range
    stuck_debris = plan_stuck(streams[0], n, "debris", spec.stuck_debris_count,
                              spec.debris_radius, rr, aspect)
    refract = []
    if spec.refracting_drop_count:
        refract = plan_contamination(streams[1], n, "refract", spec.refracting_drop_count,
                                     spec.drop_radius, spec.drift, spec.lifetime_frames, aspect,
                                     flushes, rr)
    sliding = plan_sliding(streams[2], n, spec.sliding_drop_count, spec.drop_radius, rr,
                           spec.slide_speed, spec.slide_direction_deg, aspect, flushes)
    stuck_drops = plan_stuck(streams[3], n, "refract", spec.stuck_drop_count, spec.drop_radius,
                             rr, aspect)
    films = plan_films(streams[4], n, spec.film_count, spec.film_radius, spec.film_haze, aspect)
    return [stuck_debris, refract, sliding, stuck_drops, films]


def set_depth_modes(spec: SynthSpec, families: list[list[Blob]],
                    rng: np.random.Generator) -> None:
    """Every blob's depth mode (only matters with `depth_corruption`); `model` leaves them be."""
    if spec.depth_corruption and spec.depth_corruption_mode != "model":
        assign_depth_modes(families, spec.depth_corruption_mode, rng)


def plan_stuck(rng: np.random.Generator, frames: int, kind: str, count: int, radius: float,
               radius_range: tuple[float, float] | None, aspect: float) -> list[Blob]:
    """`count` blobs alive on every frame, at fixed pixels with a fixed outline."""
    out = []
    for slot_rng in rng.spawn(count):
        blob = make_blob(slot_rng, kind, 0, frames, radius, 0.0, aspect, radius_range)
        blob.phases = np.repeat(blob.phases[:1], frames, axis=0)
        out.append(blob)
    return out


def plan_sliding(rng: np.random.Generator, frames: int, count: int, radius: float,
                 radius_range: tuple[float, float] | None, speed: float, direction_deg: float,
                 aspect: float, flushes: list[tuple[int, int]]) -> list[Blob]:
    """`count` slots of drops sliding at `speed` along `direction_deg`: the first of a slot is on
    the lens at frame 0, each later one enters from upstream after a gap of up to MAX_GAP."""
    th = np.radians(direction_deg)
    along, across = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    half_along = 0.5 * aspect * abs(np.cos(th)) + 0.5 * abs(np.sin(th))
    half_across = 0.5 * aspect * abs(np.sin(th)) + 0.5 * abs(np.cos(th))
    k = np.arange(2, 5)
    blobs: list[Blob] = []
    for slot_rng in rng.spawn(count):
        start, first = 0, True
        while start < frames:
            r = blob_radius(slot_rng, radius, radius_range)
            reach = 1.3 * r
            s0 = slot_rng.uniform(-0.8, 0.8) * half_along if first else -(half_along + reach)
            q = slot_rng.uniform(-0.8, 0.8) * half_across
            stop = min(start + int(np.ceil((half_along + reach - s0) / speed)) + 1, frames)
            for _, fe in flushes:
                if start < fe < stop and slot_rng.random() < DROP_WASH_PROB:
                    stop = fe
                    break
            harm = np.array([SLIDE_ELONGATION, SLIDE_FRONT, slot_rng.uniform(0.0, 0.03)])
            phase0 = np.array([-2.0 * th, -3.0 * th, slot_rng.uniform(0.0, 2.0 * np.pi)])
            steps = np.arange(stop - start)
            centre = (s0 + speed * steps)[:, None] * along + q * across
            blobs.append(Blob(kind="refract", start=start, stop=stop, centre=centre, radius=r,
                              harmonics=harm / np.sqrt(k - 1),
                              phases=np.repeat(phase0[None], stop - start, axis=0)))
            start, first = stop + int(slot_rng.integers(0, MAX_GAP + 1)), False
    return blobs


def plan_films(rng: np.random.Generator, frames: int, count: int, radius: float, haze: float,
               aspect: float) -> list[Blob]:
    """`count` films alive on every frame, fixed; each with its own haze (0.6…1 × `haze`)."""
    out = []
    for slot_rng in rng.spawn(count):
        r = radius * float(np.exp(slot_rng.uniform(np.log(0.75), np.log(1.3))))
        k = np.arange(2, 4)
        harm = slot_rng.uniform(0.0, 0.12, len(k)) / np.sqrt(k - 1)
        phases = np.repeat(slot_rng.uniform(0.0, 2.0 * np.pi, len(k))[None], frames, axis=0)
        c = np.array([slot_rng.uniform(-0.35, 0.35) * aspect, slot_rng.uniform(-0.3, 0.3)])
        out.append(Blob(kind="film", start=0, stop=frames, centre=np.repeat(c[None], frames, 0),
                        radius=r, harmonics=harm, phases=phases,
                        strength=haze * float(slot_rng.uniform(0.6, 1.0))))
    return out


@dataclass
class MoreLensResult:
    image: np.ndarray  # (H, W, 3) float32
    depth_mm: np.ndarray  # (H, W) float64
    drop_mask: np.ndarray  # (H, W) bool: ball-lens drops
    film_mask: np.ndarray  # (H, W) bool


def apply_more_lens(image: np.ndarray, depth: np.ndarray, blobs: list[Blob], frame: int,
                    view: np.ndarray, spec: SynthSpec,
                    depth_noise: np.ndarray | None = None) -> MoreLensResult:
    """Composite the ball-lens drops, then the films (on the window, nearest the sensor: they
    blur and veil everything in front of them) alive at `frame`."""
    h, w = image.shape[:2]
    img, dep = image.copy(), depth.copy()
    drops, films = np.zeros((h, w), bool), np.zeros((h, w), bool)
    for blob in blobs:
        if blob.kind != "refract" or not blob.active(frame):
            continue
        geo = blob_geometry(blob, frame, w, h)
        if geo is None:
            continue
        (v0, v1, u0, u1), cu, cv, dx, dy, phi, rho, _, alpha = geo
        inside = rho < 1.0
        if not inside.any():
            continue
        col, (map_x, map_y) = _ball_lens_colour(img, blob, cu, cv, dx, dy, phi, rho, spec)
        if spec.depth_corruption:
            seen = cv2.remap(depth.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST,
                             borderMode=cv2.BORDER_REPLICATE)
            corrupt_under(dep[v0:v1, u0:u1], inside, blob.depth_mode, seen, rho, depth_noise,
                          (v0, v1, u0, u1))
        patch = img[v0:v1, u0:u1]
        a = alpha[..., None]
        patch[:] = patch * (1.0 - a) + col * a
        drops[v0:v1, u0:u1] |= inside
    alive = [b for b in blobs if b.kind == "film" and b.active(frame)]
    if alive:
        img = _apply_films(img, dep, alive, frame, spec, films, depth_noise)
    return MoreLensResult(image=img, depth_mm=dep, drop_mask=drops & view, film_mask=films & view)


def _ball_lens_colour(img, blob, cu, cv, dx, dy, phi, rho, spec: SynthSpec):
    """A drop as a ball lens: the scene magnified (inverted) about its centre, slightly blurred,
    a dark band and a bright meniscus ring at its steep edge, the lamp's highlight."""
    h, w = img.shape[:2]
    r_px = blob.radius * h
    s = (-1.0 if spec.drop_inverted else 1.0) / spec.drop_magnification
    map_x = (cu + dx * s).astype(np.float32)
    map_y = (cv + dy * s).astype(np.float32)
    seen = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    seen = cv2.GaussianBlur(seen, (0, 0), BALL_BLUR * r_px + 0.3)
    toward = np.arctan2((h - 1) / 2.0 - cv, (w - 1) / 2.0 - cu)  # the lamp, at the lens centre
    facing = 0.55 + 0.45 * np.cos(phi - toward)
    band = 1.0 - BALL_BAND * np.exp(-(((rho - 0.84) / 0.06) ** 2))
    rim = BALL_RIM * np.exp(-(((rho - 0.95) / 0.04) ** 2)) * facing
    qx, qy = dx / r_px, dy / r_px
    hx, hy = 0.4 * np.cos(toward), 0.4 * np.sin(toward)
    spot = BALL_HIGHLIGHT * np.exp(-((qx - hx) ** 2 + (qy - hy) ** 2) / (2 * 0.08**2))
    col = (seen * BALL_GAIN + 0.02) * band[..., None] + (rim + spot)[..., None]
    return np.clip(col, 0.0, 1.0).astype(np.float32), (map_x, map_y)


def _apply_films(img, dep, films: list[Blob], frame: int, spec: SynthSpec, mask: np.ndarray,
                 depth_noise):
    """Blur and veil the image under each film (its weight rises smoothly from 0 on the outline
    to 1 a FILM_EDGE share inside); depth under the film too, with depth corruption on."""
    h, w = img.shape[:2]
    sigma = spec.film_blur * h
    blurred = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img
    local = cv2.GaussianBlur(img, (0, 0), FILM_VEIL_SIGMA * h)
    veil = (1.0 - FILM_VEIL_MIX) * local + FILM_VEIL_MIX * FILM_VEIL
    dblur = _blur_valid(dep, sigma) if spec.depth_corruption else None
    out = img.copy()
    for blob in films:
        geo = blob_geometry(blob, frame, w, h)
        if geo is None:
            continue
        box, rho = geo[0], geo[6]
        v0, v1, u0, u1 = box
        inside = rho < 1.0
        wgt = smoothstep((1.0 - rho) / FILM_EDGE).astype(np.float32)
        hz = (blob.strength * wgt)[..., None]
        patch = out[v0:v1, u0:u1]
        mixed = patch * (1.0 - wgt[..., None]) + blurred[v0:v1, u0:u1] * wgt[..., None]
        patch[:] = mixed * (1.0 - hz) + veil[v0:v1, u0:u1] * hz
        mask[v0:v1, u0:u1] |= inside
        if dblur is not None:
            _film_depth(dep[v0:v1, u0:u1], dblur[v0:v1, u0:u1], wgt, blob, rho, inside,
                        None if depth_noise is None else depth_noise[v0:v1, u0:u1])
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _film_depth(dep, dblur, wgt, blob: Blob, rho, inside, noise) -> None:
    """Depth under a film: `model` = blurred and pulled nearer by the haze; `holes` where the
    film is thick; `near` drawn toward lens distance; `noise` with the film's weight."""
    model = (dep * (1.0 - wgt) + dblur * wgt) * (1.0 - FILM_DEPTH_BIAS * blob.strength * wgt)
    model = np.where(dep > 0, model, 0.0)
    mode = blob.depth_mode
    if mode == "holes":
        model[wgt >= FILM_HOLE_WEIGHT] = 0.0
    elif mode == "near":
        model = (1.0 - wgt) * model + wgt * near_depth(rho)
    elif mode == "noise":
        if noise is None:
            raise ValueError("depth mode 'noise' needs the frame's depth noise")
        model = np.maximum(model * (1.0 + NOISE_REL * wgt * noise), 0.1) * (model > 0)
    dep[inside] = model[inside]


def _blur_valid(dep: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of the depth over valid (> 0) pixels only: no "no hit" zeros bleed in."""
    if sigma <= 0:
        return dep
    valid = (dep > 0).astype(np.float32)
    num = cv2.GaussianBlur((dep * valid).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid, (0, 0), sigma)
    return np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0.0).astype(np.float64)
