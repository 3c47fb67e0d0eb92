"""Lens masks from the whole recording: each frame against earlier *and* later frames.

The online evidence (slam/lens.py) can only compare frame t with frames before it, so a new
artefact cannot be called until the camera has moved past it. Offline, the later frames already
show it staying at its pixels while the tissue moves. Per frame t of a *lens interval* (a run of
reliable frames between flushes: a flush changes the lens, so no comparison crosses one):

- the two hypotheses of slam/lens.py (`pair_evidence`) against t ± k for k in `gaps_frames`;
- a flat patch over texture votes lens: the prediction (the other frame warped by the rigid
  flow) has texture, the frame is flat, and the other frame is flat at the same pixel too — a
  film or a blurred drop low-passes the tissue behind it and stays put. Abstention is gated on
  the texture the *prediction* has, not on what the frame shows; textureless tissue has a
  textureless prediction and abstains;
- the scene hypothesis takes its depth from the online map's render where the frame's own is
  missing or spuriously near (a drop's or debris' depth reading), so degraded depth does not
  silence the evidence.

The per-frame scores are log-likelihood ratios of a two-state (lens / tissue) Markov chain per
pixel with a persistence prior (`persistence_frames`); a forward–backward pass gives every frame
the posterior from the whole interval, so an artefact is called from its first frame. Memory is
one window of frames plus two (H, W) messages: the forward messages go to a scratch HDF5 file.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from endomd_batch.refine.settings import RefineSettings
from endomd_batch.slam.lens import LensFrame, lens_frame, pair_evidence
from endomd_batch.slam.lens_mask import complete_mask
from endomd_batch.slam.lens_settings import LensEvidenceSettings

SATURATED_GREY = 250  # a specular highlight clips: flat for optical, not lens, reasons


@dataclass(frozen=True)
class EvidenceFrame:
    """What the evidence needs of one reliable frame."""

    position: int
    lens: LensFrame
    saturated: np.ndarray  # (H, W) bool


def scene_depth(depth: np.ndarray, valid: np.ndarray, map_depth: np.ndarray | None,
                map_alpha: np.ndarray | None, rel: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The depth the scene hypothesis uses: the frame's own, replaced by the map's render where
    the frame has none or reads nearer than the map by more than `rel` of the map's depth (an
    artefact on the lens reads near-lens depth or none; the tissue is where the map is).
    Returns (depth, valid, near): `near` marks the frame's spuriously near readings."""
    depth = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool)
    if map_depth is None:
        return depth, valid, np.zeros_like(valid)
    have_map = (map_alpha >= 0.5) & (map_depth > 0)
    near = valid & have_map & (depth < (1.0 - rel) * map_depth)
    use_map = have_map & (~valid | near)
    return np.where(use_map, map_depth, depth).astype(np.float32), valid | use_map, near


PIXEL_PATCH_PX = 3  # the pixel-scale comparison's window


def pixel_score(cur_tex: np.ndarray, other_tex: np.ndarray, warped: np.ndarray,
                noise_std: float) -> tuple[np.ndarray, np.ndarray]:
    """(score in [−1, 1], decisive) of the two hypotheses at the scale of a pixel: the mean
    squared texture difference over a 3×3 window against the other frame at the same pixel
    (lens) and against its rigid-flow warp (scene). A 7-px NCC patch centred just outside an
    artefact is dominated by the artefact's fixed texture and votes lens; the pixel's own 3×3
    neighbourhood follows the tissue and votes scene, so the halo of half a patch is trimmed.
    Decisive where one hypothesis explains the window within noise and the other does not."""
    k = (PIXEL_PATCH_PX, PIXEL_PATCH_PX)
    e_lens = cv2.boxFilter((cur_tex - other_tex) ** 2, cv2.CV_32F, k,
                           borderType=cv2.BORDER_REFLECT)
    e_scene = cv2.boxFilter((cur_tex - warped) ** 2, cv2.CV_32F, k,
                            borderType=cv2.BORDER_REFLECT)
    n2 = np.float32(2.0 * noise_std ** 2)  # a difference of two noisy frames: 2σ²
    lo, hi = np.minimum(e_lens, e_scene), np.maximum(e_lens, e_scene)
    decisive = (lo <= 2.0 * n2) & (hi >= 4.0 * lo + 4.0 * n2)
    score = ((e_scene - e_lens) / (e_scene + e_lens + n2)).astype(np.float32)
    return score, decisive


def frame_score(cur: EvidenceFrame, others: list[EvidenceFrame], K: np.ndarray,
                s: LensEvidenceSettings, flat_ratio: float) -> np.ndarray:
    """(H, W) float32 in [−1, 1]: the mean over the decisive comparisons of (NCC_lens −
    NCC_scene)/scale, a flat-over-texture comparison counting +1, and the pixel-scale
    comparison (`pixel_score`); 0 where none decides."""
    h, w = cur.lens.depth.shape
    score_sum = np.zeros((h, w), np.float32)
    n_dec = np.zeros((h, w), np.int32)
    tex2 = np.float32(s.min_texture_std ** 2)
    noise2 = np.float32(s.noise_std ** 2)
    cur_flat = (cur.lens.stats.var < tex2) & ~cur.saturated
    for o in others:
        ev = pair_evidence(cur.lens, o.lens, K, s)
        best = np.maximum(ev.lens_ncc, ev.scene_ncc)
        decisive = ev.usable & (best >= s.match_ncc)
        diff = np.clip((ev.lens_ncc - ev.scene_ncc) / np.float32(s.ncc_difference_scale), -1, 1)
        flat = (ev.seen & cur_flat & (ev.pred_var >= tex2)
                & (ev.pred_var >= flat_ratio * (cur.lens.stats.var + noise2))
                & (o.lens.stats.var < tex2) & ~o.saturated)
        diff = np.where(flat, np.float32(1.0), np.where(decisive, diff, np.float32(0.0)))
        px, px_dec = pixel_score(cur.lens.texture, o.lens.texture, ev.warped, s.noise_std)
        px_dec &= ev.seen & ~flat
        score_sum += diff + np.where(px_dec, px, np.float32(0.0))
        n_dec += (decisive | flat).astype(np.int32) + px_dec
    return np.where(n_dec > 0, score_sum / np.maximum(n_dec, 1), 0.0).astype(np.float32)


def persistence(log_odds: np.ndarray, switch: float) -> np.ndarray:
    """One step of the two-state chain on log-odds: log(((1−q)e^x + q) / (q e^x + 1 − q)),
    written with logaddexp so it stays finite for any x."""
    x = log_odds.astype(np.float32)
    lq, l1q = np.float32(np.log(switch)), np.float32(np.log1p(-switch))
    return (np.logaddexp(l1q + x, lq) - np.logaddexp(lq + x, l1q)).astype(np.float32)


def final_mask(posterior_log_odds: np.ndarray, s: LensEvidenceSettings
               ) -> tuple[np.ndarray, np.ndarray]:
    """(soft evidence m in [0, 1], called mask) after the online completion (rims closed,
    enclosed insides filled). A band of half a patch along an artefact's outline stays
    undecided: a patch there holds both the artefact and the moving tissue, so neither
    hypothesis matches it; growing the mask into it calls tissue next to false calls as readily
    as lens next to true ones (README "Hindsight pass")."""
    m = (1.0 / (1.0 + np.exp(-posterior_log_odds.astype(np.float32)))).astype(np.float32)
    return complete_mask(m, s)


def lens_intervals(reliable: list[bool]) -> list[list[int]]:
    """Runs of reliable positions: a closed gate (a flush, a blind interval) ends a lens
    interval, since the lens may have been washed there."""
    out, run = [], []
    for pos, ok in enumerate(reliable):
        if ok:
            run.append(pos)
        elif run:
            out.append(run)
            run = []
    if run:
        out.append(run)
    return out


class WindowedFrames:
    """Frames of one interval, built once and kept while they are within the largest gap of the
    frame being scored (memory: 2·max(gaps) + 1 frames)."""

    def __init__(self, positions: list[int], build: Callable[[int], EvidenceFrame], reach: int):
        self.positions = positions
        self.build = build
        self.reach = reach
        self.cache: dict[int, EvidenceFrame] = {}

    def around(self, i: int, gaps: list[int]) -> tuple[EvidenceFrame, list[EvidenceFrame]]:
        """Frame i of the interval and its comparison frames at i ± k."""
        lo, hi = i - self.reach, i + self.reach
        for j in [j for j in self.cache if j < lo or j > hi]:
            del self.cache[j]
        want = [i] + [j for k in gaps for j in (i - k, i + k) if 0 <= j < len(self.positions)]
        for j in want:
            if j not in self.cache:
                self.cache[j] = self.build(self.positions[j])
        return self.cache[i], [self.cache[j] for j in want[1:]]


def interval_scores(positions: list[int], build: Callable[[int], EvidenceFrame], K: np.ndarray,
                    s: LensEvidenceSettings, r: RefineSettings) -> Iterator[np.ndarray]:
    """The per-frame log-likelihood ratio of each frame of one interval, in order."""
    frames = WindowedFrames(positions, build, max(r.gaps_frames))
    for i in range(len(positions)):
        cur, others = frames.around(i, r.gaps_frames)
        yield (s.evidence_per_frame * frame_score(cur, others, K, s, r.flat_texture_ratio)
               ).astype(np.float32)


def evidence_frame(position: int, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray,
                   pose: np.ndarray, s: LensEvidenceSettings) -> EvidenceFrame:
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return EvidenceFrame(position, lens_frame(position, rgb, depth, valid, pose, s),
                         grey >= SATURATED_GREY)
