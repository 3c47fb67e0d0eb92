"""The per-sequence online loop: a state machine over INIT, TRACKING and LOST (README "The SLAM",
"Architecture": per frame and the paper's equations, function by function).

`SlamSystem.process` runs the current mode's handler, which returns an `Outcome`; `_commit` alone
applies it, following the transition table `next_mode` (loop_state.py); the frame's tail — lens
evidence, mapping (safe mapping, Eq. 5), the transient hand-on, the log row — is frame_tail.py.
With memory.enabled = false the loop is the paper's baseline (no gate, no relocalization).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.data.framestore import Frame
from endomd_batch.device import resolve_device
from endomd_batch.geometry.se3 import inv, rotation_angle_deg
from endomd_batch.matching.base import Matches, MatchImage
from endomd_batch.slam.frame_log import FrameLog, FramePath, SlamResult, TransientFrame
from endomd_batch.slam.frame_tail import (
    FrameMapping,
    FrameTailRecord,
    Stopwatch,
    covered_fraction,
    frame_log,
    transient_frame,
)
from endomd_batch.slam.gate import gate, maps_static
from endomd_batch.slam.lens import LensEvidence
from endomd_batch.slam.loop_state import (
    Keyframing,
    LoopState,
    Mode,
    Outcome,
    Restore,
    decode_state,
    encode_state,
    next_mode,
)
from endomd_batch.slam.mapper import MapperSettings, StaticMapper
from endomd_batch.slam.memory import Keyframe, KeyframeBank
from endomd_batch.slam.motion import interpolate, map_search_path, mean_velocity, prior_step
from endomd_batch.slam.relocalize import (
    Candidate,
    Relocalization,
    best_solved,
    choose,
    extend_chain,
    track_map_view,
)
from endomd_batch.slam.tracker import DepthView, TrackResult, track
from endomd_batch.splat import Camera

__all__ = ["FrameLog", "FramePath", "Mode", "Outcome", "SlamResult", "SlamSystem",
           "TransientFrame"]


class MatcherLike(Protocol):
    def match(self, ref: MatchImage, cur: MatchImage) -> Matches: ...

    def descriptor(self, img: MatchImage) -> np.ndarray: ...


class SlamSystem:
    def __init__(self, cfg: EndoMDConfig, K: np.ndarray, width: int, height: int,
                 matcher: MatcherLike, device: torch.device | None = None,
                 on_transient: Callable[[TransientFrame], None] | None = None):
        self.cfg = cfg
        self.K = np.asarray(K, np.float64)
        self.matcher = matcher
        self.device = device or resolve_device(cfg.device)
        self.rng = np.random.default_rng(cfg.seed)
        self.camera = Camera.from_K(self.K, width, height)
        self.mapper = StaticMapper(MapperSettings.from_config(cfg), self.camera, self.device,
                                   self.rng)
        self.state = self._fresh_state()
        self.on_transient = on_transient
        le = cfg.decomposition.lens_evidence
        self.lens = LensEvidence(le, self.K, width, height) if le.enabled else None
        self.mapping = FrameMapping(cfg, self.mapper, self.lens, self.device)
        self._handlers = {Mode.INIT: self._initialize, Mode.TRACKING: self._track_reference,
                          Mode.LOST: self._recover}

    def _fresh_state(self) -> LoopState:
        mem = self.cfg.memory
        return LoopState.fresh(KeyframeBank(mem.bank_size, mem.protect_recent),
                               mem.motion_prior_frames, self.cfg.mapping.window_keyframes)

    @property
    def logs(self) -> list[FrameLog]:
        return self.state.logs

    # -- the loop -----------------------------------------------------------------------------
    def process(self, f: Frame) -> FrameLog:
        watch = Stopwatch(self.device)  # synchronizes: relocalization renders run asynchronously
        img, dv = MatchImage(f.position, f.rgb), DepthView(f.depth, f.valid)
        with watch.part("track"):
            outcome = self._handlers[self.state.mode](img, dv)
            keyframe = self._commit(f, img, outcome)
        s = self.state
        mapped = maps_static(outcome.reliable, self.cfg.memory.enabled)
        with watch.part("map"):  # the lens evidence counts as mapping
            lens = self.mapping.update_lens_evidence(f, outcome)
            stats = self.mapping.map_frame(f, outcome.pose, mapped, lens, s.window,
                                           joins_window=keyframe)
        rendered = self.mapper.transient_render(f.position)
        # frees the sets of the frames outside the mapping window (this one's rendered first)
        self.mapper.release_transients(v.position for v in s.window)
        handed = transient_frame(f, rendered, lens, self.camera)
        if rendered is not None:
            s.transient_alpha_prev = handed.alpha  # Eq. 1's weights for the next frame
        if handed is not None and self.on_transient is not None:
            self.on_transient(handed)
        s.prev = (img, dv)
        log = frame_log(f, outcome, keyframe, FrameTailRecord(
            mapped, stats, len(self.mapper.field),
            None if rendered is None else covered_fraction(handed.alpha),
            None if lens is None else float(lens.lens_mask.mean())), watch.ms)
        s.logs.append(log)
        return log

    # -- the modes' handlers ------------------------------------------------------------------
    def _initialize(self, img: MatchImage, dv: DepthView) -> Outcome:
        return Outcome(np.eye(4), FramePath.INIT, None, True)

    def _track_reference(self, img: MatchImage, dv: DepthView) -> Outcome:
        ref = self.state.ref
        r = self._track(MatchImage(ref.position, ref.rgb), DepthView(ref.depth, ref.valid), img, dv)
        if not self.cfg.memory.enabled or self._passes_gate(r):
            return Outcome(ref.pose @ r.T_cur_to_ref, FramePath.TRACKED, r, True)
        return self._recover(img, dv, rejected=r)

    def _recover(self, img: MatchImage, dv: DepthView, rejected: TrackResult | None = None
                 ) -> Outcome:
        """LOST (or TRACKING with the gate closed, `rejected` the reference's track): track
        against the previous frame, relocalize, re-anchor, or follow the motion prior."""
        s = self.state
        step = None if s.prev is None else self._track(s.prev[0], s.prev[1], img, dv)
        joined = step is not None and self._passes_gate(step)
        chain = s.chain if step is None else extend_chain(s.chain, len(s.poses), step, joined)
        # search the map only once the view is usable again: the frame tracks reliably against
        # its predecessor (a blind frame would only waste the renders)
        reloc = self._relocalize(img, dv, search_map=joined)
        if reloc.accepted is not None:
            c = reloc.accepted
            return Outcome(c.pose, FramePath.RELOCALIZED, c.result, True, chain)
        if len(chain) > self.cfg.memory.reanchor_frames:
            # re-anchor: the chain's first frame keeps its motion-prior pose, the rest follow
            # their frame-to-frame motion (see _reanchor)
            anchor = s.poses[chain[0][0]]
            return Outcome(anchor @ chain[-1][1], FramePath.REANCHORED, step, True, chain)
        judged = rejected if rejected is not None else (reloc.best and reloc.best.result)
        return Outcome(self._prior_pose(), FramePath.LOST, judged, False, chain)

    # -- the one place that commits a frame's outcome -----------------------------------------
    def _commit(self, f: Frame, img: MatchImage, o: Outcome) -> bool:
        """Apply an outcome as `next_mode` says: trajectory, chain, mode and keyframes. Returns
        whether the frame became a keyframe."""
        s = self.state
        t = next_mode(s.mode, o)
        if o.chain is not None:
            s.chain = o.chain
        if t.reanchors:
            self._reanchor()
        s.poses.append(o.pose)
        s.reliable.append(o.reliable)
        idx = len(s.poses) - 1
        if t.fills_blind:
            self._fill_lost_interval(idx)
        if t.starts_lost:
            s.lost_since = idx
        if o.reliable:
            s.lost_since, s.chain = None, []
            self._accept(o.pose)
        s.mode = t.mode
        keyframe = t.keyframe is Keyframing.ALWAYS or (
            t.keyframe is Keyframing.IF_NEEDED and self._needs_keyframe(o.pose, o.track.rho))
        if keyframe:
            self._make_keyframe(f, img, o.pose)
        return keyframe

    def _reanchor(self) -> None:
        """The chain's frames follow their frame-to-frame motion from its first frame's pose;
        the motion prior restarts from the chain."""
        s = self.state
        anchor = s.poses[s.chain[0][0]]
        for k, rel in s.chain[1:-1]:
            s.poses[k] = anchor @ rel
        rels = [anchor @ rel for _, rel in s.chain]
        s.recent_reliable.clear()
        s.recent_reliable.extend(rels[-(self.cfg.memory.motion_prior_frames + 1):])

    def _fill_lost_interval(self, end: int) -> None:
        """Interpolate the poses of the blind frames between the last reliable one and `end`."""
        s = self.state
        start = (s.lost_since or end) - 1
        if start < 0:
            return
        a, b = s.poses[start], s.poses[end]
        n = end - start
        for k in range(start + 1, end):
            s.poses[k] = interpolate(a, b, (k - start) / n)

    def _accept(self, pose: np.ndarray) -> None:
        self.state.recent_reliable.append(pose.copy())
        self.state.velocity = mean_velocity(list(self.state.recent_reliable))

    def _make_keyframe(self, f: Frame, img: MatchImage, pose: np.ndarray) -> None:
        s = self.state
        kf = Keyframe(f.position, pose.copy(), f.rgb, f.depth, f.valid, self.matcher.descriptor(img))
        s.bank.add(kf)
        s.ref = kf
        s.keyframe_positions.append(f.position)

    def _needs_keyframe(self, pose: np.ndarray, rho: float) -> bool:
        t = self.cfg.tracking
        rel = inv(self.state.ref.pose) @ pose
        return (rho < t.keyframe_min_rho
                or np.linalg.norm(rel[:3, 3]) > t.keyframe_max_translation_mm
                or rotation_angle_deg(rel[:3, :3]) > t.keyframe_max_rotation_deg)

    # -- tracking and relocalization ----------------------------------------------------------
    def _track(self, ref_img: MatchImage, ref_depth: DepthView, img: MatchImage,
               dv: DepthView) -> TrackResult:
        """Eq. 1–2: T_tk from the matches, weighted by the tracking mask."""
        m = self.matcher.match(ref_img, img)
        return track(m, dv, ref_depth, self.K, self.cfg.tracking, self.cfg.matching.grid_step_px,
                     transient_alpha=self._tracking_mask())

    def _tracking_mask(self) -> np.ndarray | None:
        """What Eq. 1 down-weights: α^t_{t−1}, and with lens evidence max(m, α^t_{t−1}), m the
        evidence after frame t−1 (an artefact stays at its pixels, so it carries to frame t,
        whose own evidence needs its pose)."""
        a = self.state.transient_alpha_prev
        if self.lens is None:
            return a
        m = self.lens.maps.lens
        return m if a is None else np.maximum(a, m)

    def _passes_gate(self, r: TrackResult) -> bool:
        return r.solved and gate(r.rho, r.n_valid, self.cfg.gate)

    def _prior_pose(self) -> np.ndarray:
        s = self.state
        lost_for = 0 if s.lost_since is None else len(s.poses) - s.lost_since
        return s.poses[-1] @ prior_step(s.velocity, lost_for + 1, self.cfg.memory)

    def _relocalize(self, img: MatchImage, dv: DepthView, search_map: bool) -> Relocalization:
        """Eq. 4 over retrieved keyframes — and, when `search_map`, over views rendered from the
        static map along the motion prior's path, each aligned by depth ICP."""
        s = self.state
        desc = self.matcher.descriptor(img)
        cands: list[Candidate] = []
        for kf in s.bank.retrieve(desc, self.cfg.memory.candidates):
            r = self._track(MatchImage(kf.position, kf.rgb), DepthView(kf.depth, kf.valid), img, dv)
            cands.append(Candidate(kf.pose @ r.T_cur_to_ref, r))
        if search_map and len(self.mapper.field):
            base = (s.lost_since if s.lost_since is not None else len(s.poses)) - 1
            path = map_search_path(s.poses[base], len(s.poses) - base, s.velocity,
                                   self.cfg.memory)
            mem, trk, step = self.cfg.memory, self.cfg.tracking, self.cfg.matching.grid_step_px
            best = best_solved([track_map_view(self.mapper, p, dv, self.K, mem, trk, step)
                                  for p in path])
            if best is not None:
                cands.append(best)
        return choose(cands, self._passes_gate)

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the loop needs to continue bit for bit, as tensors and plain values (no
        pickle on load: torch.load(weights_only=True)); frame images are re-read on load."""
        return {
            "n_processed": len(self.state.logs),
            "loop": encode_state(self.state),
            "mapper": self.mapper.state_dict(),
            "lens": None if self.lens is None else self.lens.state_dict(),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict, frame_at: Callable[[int], Frame]) -> None:
        """Restore a state_dict; `frame_at(position)` returns that frame of the same store."""
        restore = Restore(frame_at, self.device)
        self.state = decode_state(state["loop"], restore, self._fresh_state())
        self.mapper.load_state_dict(state["mapper"])
        if self.lens is not None:
            self.lens.load_state_dict(state["lens"], restore)
        self.rng.bit_generator.state = state["rng"]

    def result(self) -> SlamResult:
        s = self.state
        return SlamResult(
            poses=np.stack(s.poses) if s.poses else np.zeros((0, 4, 4)),
            frame_index=np.array([lg.frame for lg in s.logs], dtype=np.int64),
            logs=s.logs,
            mapper=self.mapper,
            keyframes=list(s.keyframe_positions),
        )
