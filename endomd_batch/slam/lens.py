"""Lens evidence m_t(u): camera-attached artefacts told from the tissue by how they move
(README "Lens evidence": the hypotheses, abstention, the accumulation and their settings).

A lens artefact stays at its pixel while the tissue moves with the rigid flow that D_t, K and
the tracked poses predict; each pixel is scored for both (NCC of the high-passed log image
against earlier reliable frames) and the evidence accumulates as decaying log-odds in image
coordinates. All functions are pure except `LensEvidence`, the accumulator, whose whole state is
in `state_dict` (the frames themselves are re-read on resume); rims are closed by lens_mask.py.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from endomd_batch.checkpoint_codec import (
    ARRAY,
    Codec,
    Restore,
    decode_into,
    encode,
    to_array,
    to_tensor,
)
from endomd_batch.geometry import pinhole
from endomd_batch.geometry.se3 import inv
from endomd_batch.slam.lens_mask import complete_mask
from endomd_batch.slam.lens_settings import LensEvidenceSettings

_LOG_EPS = 1.0 / 255.0  # one grey level: keeps log() finite on black pixels
# A pixel whose frame evidence leans this far toward "scene" (half a unit of the NCC difference,
# averaged over its decisive pairs) is confirmed tissue for the retroactive clean-up
SCENE_CONFIRMED_SCORE = -0.5
# The depth is smooth around a pixel when its 3×3 neighbourhood spans at most
# occlusion_rel_tol of its depth (the free-space test is trusted only there)
_SMOOTH_DEPTH_KERNEL = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class LensFrame:
    """One frame as the evidence reads it (a reliable frame of the history, or the current)."""

    position: int  # frame-store position
    texture: np.ndarray  # (H, W) float32 high-passed log intensity (see `texture_image`)
    depth: np.ndarray  # (H, W) mm
    valid: np.ndarray  # (H, W) bool: valid depth inside the scope's view
    pose: np.ndarray  # (4, 4) camera-to-world
    stats: PatchStats  # the texture's patch means and variances (computed once per frame)
    smooth: np.ndarray  # (H, W) bool: the depth is smooth around the pixel (no depth edge)


@dataclass(frozen=True)
class PatchStats:
    """Box-filtered mean and variance of an image over square patches."""

    mean: np.ndarray
    var: np.ndarray

    @classmethod
    def of(cls, a: np.ndarray, patch_px: int) -> PatchStats:
        m = _box(a, patch_px)
        return cls(m, np.maximum(_box(a * a, patch_px) - m * m, 0.0))


def _box(x: np.ndarray, patch_px: int) -> np.ndarray:
    return cv2.boxFilter(x, cv2.CV_32F, (patch_px, patch_px), borderType=cv2.BORDER_REFLECT)


def _ncc(a: np.ndarray, sa: PatchStats, b: np.ndarray, sb: PatchStats, patch_px: int,
         noise: float) -> np.ndarray:
    cov = _box(a * b, patch_px) - sa.mean * sb.mean
    s2 = np.float32(noise * noise)
    return cov / np.sqrt((sa.var + s2) * (sb.var + s2))


@dataclass(frozen=True)
class PairEvidence:
    """What one earlier frame says about each pixel of the current one."""

    lens_ncc: np.ndarray  # (H, W) NCC of the lens hypothesis
    scene_ncc: np.ndarray  # (H, W) NCC of the scene hypothesis
    usable: np.ndarray  # (H, W) bool: the pixel does not abstain for this pair
    flow_px: np.ndarray  # (H, W) rigid-flow magnitude
    free_space: np.ndarray  # (H, W) bool: the earlier frame saw *through* the pixel's 3D point
    pred_var: np.ndarray  # (H, W) patch variance of the prediction (the other frame, warped)
    seen: np.ndarray  # (H, W) bool: geometry allows a comparison (usable but for the texture)
    warped: np.ndarray  # (H, W) the other frame's texture warped by the rigid flow


@dataclass(frozen=True)
class LensMaps:
    """The evidence after frame t, in frame t's pixels."""

    lens: np.ndarray  # (H, W) float32 m_t in [0, 1] (soft; filled rims carry their rim's value)
    lens_mask: np.ndarray  # (H, W) bool: called lens artefact (m_t ≥ threshold, rims filled)
    untrusted: np.ndarray  # (H, W) float32 in [0, 1]: max(m_t, P(both fail)) — static weight 1 − this
    scene_confirmed: np.ndarray  # (H, W) bool: this frame's evidence said "tissue" here


def texture_image(rgb: np.ndarray, sigma_px: float) -> np.ndarray:
    """High-passed log grey image: log I − G_σ * log I (float32). Smooth multiplicative shading
    (the scope's light: falloff with distance, Lambert's cosine, vignetting) is removed; texture
    finer than σ stays."""
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    log = np.log(grey / 255.0 + _LOG_EPS)
    return log - cv2.GaussianBlur(log, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def patch_ncc(a: np.ndarray, b: np.ndarray, patch_px: int, noise: float) -> np.ndarray:
    """NCC over square patches of side `patch_px` centred on every pixel (the evidence computes
    the same through `_ncc` with each frame's patch statistics kept from its entry).

    NCC = cov(a, b) / sqrt((var a + σ²)(var b + σ²)): zero-mean, so per-patch gain and offset
    do not matter; σ = `noise` regularises it, so a flat patch correlates with nothing (≈ 0)
    instead of with noise."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    return _ncc(a, PatchStats.of(a, patch_px), b, PatchStats.of(b, patch_px), patch_px, noise)


def rigid_flow(depth: np.ndarray, K: np.ndarray, cur_to_prev: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each pixel's surface point of the current frame lands in an earlier frame.

    Returns (map_x, map_y, z_prev): the earlier frame's pixel coordinates (float32, for
    cv2.remap) and the point's depth there; `cur_to_prev` maps current camera coordinates to the
    earlier camera's (T_{t−k}^{-1} T_t)."""
    h, w = depth.shape
    f32 = np.float32
    # float32 intrinsics: the whole flow is computed in float32 (cv2.remap's map type)
    fx, fy, cx, cy = (f32(k) for k in pinhole.intrinsics_entries(K))
    # x/z, y/z of each pixel's ray, as a (1, W) row and an (H, 1) column
    rx, ry = pinhole.ray_xy(np.arange(w, dtype=f32)[None, :], np.arange(h, dtype=f32)[:, None],
                            fx, fy, cx, cy)
    z = np.asarray(depth, f32)
    R, t = cur_to_prev[:3, :3].astype(f32), cur_to_prev[:3, 3].astype(f32)
    # R (z·(rx, ry, 1)) + t, row by row of R
    xp = z * (R[0, 0] * rx + R[0, 1] * ry + R[0, 2]) + t[0]
    yp = z * (R[1, 0] * rx + R[1, 1] * ry + R[1, 2]) + t[1]
    zp = z * (R[2, 0] * rx + R[2, 1] * ry + R[2, 2]) + t[2]
    min_z = pinhole.MIN_Z_MM
    inv_z = np.where(zp > min_z, 1.0 / np.maximum(zp, f32(min_z)), f32(np.nan)).astype(f32)
    map_x, map_y = pinhole.project_inverse_depth(xp, yp, inv_z, fx, fy, cx, cy)
    return map_x, map_y, zp


def pair_evidence(cur: LensFrame, prev: LensFrame, K: np.ndarray, s: LensEvidenceSettings
                  ) -> PairEvidence:
    """The two hypotheses for every pixel of `cur` against the earlier frame `prev`."""
    h, w = cur.depth.shape
    map_x, map_y, z_prev = rigid_flow(cur.depth, K, inv(prev.pose) @ cur.pose)
    vv, uu = (c.astype(np.float32) for c in pinhole.pixel_grid(h, w))
    flow = np.hypot(map_x - uu, map_y - vv)
    inside = (map_x >= 0) & (map_x <= w - 1) & (map_y >= 0) & (map_y <= h - 1)
    warped = cv2.remap(prev.texture, map_x, map_y, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    # the earlier frame must have seen the point: valid there, and not hidden behind a nearer
    # surface (its depth at the landing pixel agrees with the point's depth)
    seen_valid = cv2.remap(prev.valid.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    seen_depth = cv2.remap(prev.depth.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    tol = s.occlusion_rel_tol * np.maximum(z_prev, pinhole.MIN_Z_MM)
    visible = np.abs(seen_depth - z_prev) <= tol
    landed = cur.valid & inside & seen_valid & np.isfinite(map_x)
    warp_ok = landed & visible
    # free space: the earlier frame measured a surface *behind* the point, i.e. it looked
    # through where the point would be — so the point is not static scene (a depth reading of
    # the lens artefact itself, or of the scene refracted by a drop). Only where the earlier
    # depth is smooth around the landing pixel: at a depth edge a pixel of pose error lands on
    # the far side.
    smooth = cv2.remap(prev.smooth.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    free_space = landed & smooth & (seen_depth - z_prev > tol)
    both_ok = warp_ok & prev.valid
    # a patch is only as good as its worst pixel: shrink the usable set by the patch radius
    r = s.patch_px // 2
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    both_ok = cv2.erode(both_ok.astype(np.uint8), kernel, borderValue=0).astype(bool)
    p, n = s.patch_px, s.noise_std
    pred = PatchStats.of(warped, p)
    scene = _ncc(cur.texture, cur.stats, warped, pred, p, n)
    lens = _ncc(cur.texture, cur.stats, prev.texture, prev.stats, p, n)
    seen = both_ok & (flow >= s.min_flow_px)
    usable = seen & (cur.stats.var >= s.min_texture_std ** 2)
    return PairEvidence(lens, scene, usable, flow, free_space, pred.var, seen, warped)


def lens_frame(position: int, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray,
               pose: np.ndarray, s: LensEvidenceSettings) -> LensFrame:
    """One frame as the evidence reads it (texture, patch statistics, depth smoothness)."""
    tex = texture_image(rgb, s.highpass_sigma_px)
    depth = np.asarray(depth, np.float32)
    k3 = _SMOOTH_DEPTH_KERNEL
    spread = cv2.dilate(depth, k3) - cv2.erode(depth, k3)
    return LensFrame(position, tex, depth, np.asarray(valid, bool), np.asarray(pose, np.float64),
                     PatchStats.of(tex, s.patch_px), spread <= s.occlusion_rel_tol * depth)


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-x))).astype(np.float32)


class LensEvidence:
    """Accumulates lens evidence over a sequence (decaying log-odds in image coordinates)."""

    def __init__(self, settings: LensEvidenceSettings, K: np.ndarray, width: int, height: int):
        self.s = settings
        self.K = np.asarray(K, np.float64)
        self.shape = (height, width)
        self.prior = _logit(settings.prior)
        self.decay = 0.5 ** (1.0 / settings.half_life_frames)
        self.history: deque[LensFrame] = deque(maxlen=max(settings.gaps_frames))
        self.lens_log_odds = np.full(self.shape, self.prior, np.float32)
        self.fail_log_odds = np.full(self.shape, self.prior, np.float32)
        # frame-store position at which each pixel was last confirmed to show tissue (−1: never)
        self.last_scene = np.full(self.shape, -1, np.int64)
        self.maps = self._maps(np.zeros(self.shape, bool))

    # -- the per-frame update --------------------------------------------------------------------
    def frame(self, position: int, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray,
              pose: np.ndarray) -> LensFrame:
        return lens_frame(position, rgb, depth, valid, pose, self.s)

    def update(self, position: int, cur: LensFrame | None) -> LensMaps:
        """Decay, then add frame t's evidence and keep it as history — `cur`, given only when
        its pose is reliable (None: the evidence just decays; the caller skips building the
        frame). Returns (and keeps as `maps`) the evidence after frame t at `position`."""
        s = self.s
        self.lens_log_odds = self.prior + self.decay * (self.lens_log_odds - self.prior)
        self.fail_log_odds = self.prior + self.decay * (self.fail_log_odds - self.prior)
        confirmed = np.zeros(self.shape, bool)
        if cur is not None:
            confirmed = self._add(cur)
            self.history.append(cur)
        lim = s.max_log_odds
        np.clip(self.lens_log_odds, -lim, lim, out=self.lens_log_odds)
        np.clip(self.fail_log_odds, -lim, lim, out=self.fail_log_odds)
        self.last_scene[confirmed] = position
        self.maps = self._maps(confirmed)
        return self.maps

    def _add(self, cur: LensFrame) -> np.ndarray:
        by_pos = {f.position: f for f in self.history}
        h, w = self.shape
        score_sum = np.zeros((h, w), np.float32)
        n_decisive = np.zeros((h, w), np.int32)
        any_fail = np.zeros((h, w), bool)
        for k in self.s.gaps_frames:
            prev = by_pos.get(cur.position - k)
            if prev is None:
                continue
            ev = pair_evidence(cur, prev, self.K, self.s)
            best = np.maximum(ev.lens_ncc, ev.scene_ncc)
            decisive = ev.usable & (best >= self.s.match_ncc)
            diff = (ev.lens_ncc - ev.scene_ncc) * np.float32(1.0 / self.s.ncc_difference_scale)
            np.clip(diff, -1.0, 1.0, out=diff)
            diff[~decisive] = 0.0
            score_sum += diff
            n_decisive += decisive
            any_fail |= ev.usable & (best < self.s.fail_ncc)
            if self.s.free_space:
                any_fail |= ev.free_space
        decided = n_decisive > 0
        score = np.where(decided, score_sum / np.maximum(n_decisive, 1), 0.0).astype(np.float32)
        beta = self.s.evidence_per_frame
        self.lens_log_odds += beta * score
        # neither hypothesis explains the patch in any usable pair: untrusted; explained: trusted
        fail = any_fail & ~decided
        self.fail_log_odds += beta * (fail.astype(np.float32) - decided.astype(np.float32))
        return decided & (score <= SCENE_CONFIRMED_SCORE)

    def _maps(self, confirmed: np.ndarray) -> LensMaps:
        m, filled = complete_mask(_sigmoid(self.lens_log_odds), self.s)
        untrusted = np.maximum(m, _sigmoid(self.fail_log_odds))
        return LensMaps(m, filled, untrusted.astype(np.float32), confirmed)

    # -- checkpoints -----------------------------------------------------------------------------
    def _state_codecs(self) -> dict[str, Codec]:
        """The accumulator's checkpointed attributes, in decoding order: the history as frame
        positions and poses (its frames are re-read and rebuilt), the maps as the pixels the last
        frame confirmed (the rest follows from the log-odds restored before them)."""
        return {
            "history": Codec(lambda h: [(int(f.position), to_tensor(f.pose)) for f in h],
                             self._decode_history),
            "lens_log_odds": ARRAY,
            "fail_log_odds": ARRAY,
            "last_scene": ARRAY,
            "maps": Codec(lambda m: to_tensor(m.scene_confirmed),
                          lambda d, r, fresh: self._maps(to_array(d))),
        }

    def _decode_history(self, d: list, r: Restore, fresh: deque[LensFrame]) -> deque[LensFrame]:
        out: deque[LensFrame] = deque(maxlen=fresh.maxlen)
        for pos, pose in d:
            f = r.frame(int(pos))
            out.append(self.frame(int(pos), f.rgb, f.depth, f.valid, to_array(pose)))
        return out

    def state_dict(self) -> dict:
        return encode(self, self._state_codecs())

    def load_state_dict(self, state: dict, restore: Restore) -> None:
        """`restore` re-reads the history's frames from the same store."""
        decode_into(self, state, self._state_codecs(), restore)
