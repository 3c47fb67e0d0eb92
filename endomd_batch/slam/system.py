"""The per-sequence online loop: a small state machine over TRACKING and LOST.

Per frame (paper sec. 3.1, with the recovery the hard case needs):

TRACKING  match against the reference keyframe, solve T_tk (Eq. 1–2), gate (Eq. 3).
          gate open → accept, keyframe policy, map (Eq. 5).
          gate closed → relocalize now (below); failing that → LOST.
LOST      the static map is frozen; the pose follows a constant-velocity motion prior.
          Relocalize (Eq. 4): up to |C_t| keyframes retrieved by global descriptor, plus a view
          rendered from the static map at the motion-prior pose (after a long blind interval
          the camera has moved on, pre-flush keyframes overlap too little, but the map holds the
          colon ahead of them); keep the hypothesis with the highest ρ; accept only if it passes
          the gate. Otherwise track against the previous frame: once `reanchor_frames`
          consecutive frames track reliably against each other, re-anchor at the motion-prior
          pose and resume TRACKING from a new keyframe.
          On recovery the blind frames' poses are interpolated between the last reliable pose
          and the recovered one (an offline tool may revise them).

With memory.enabled = false the loop is the paper's baseline: every frame is tracked against
the last keyframe and mapped; no gate, no relocalization.

Decomposition (sec. 3.2): every processed frame gets a transient set — fitted jointly with the
static field when the frame is mapped, alone over the frozen static render when the gate is
closed. Its rendered alpha α^t_t weights the matches of the next frame (Eq. 1), and is handed,
with the transient colour, to the `on_transient` callback (the stage writes the EXR masks). Sets
live while their frame is in the mapping window.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

import numpy as np
import torch

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.data.framestore import Frame
from endomd_batch.geometry.icp import icp_point_to_plane
from endomd_batch.geometry.se3 import from_rt, inv, rotation_angle_deg
from endomd_batch.matching.base import Matches, MatchImage
from endomd_batch.slam.gate import gate
from endomd_batch.slam.lens import LensEvidence, LensMaps
from endomd_batch.slam.mapper import MapView, StaticMapper
from endomd_batch.slam.memory import Keyframe, KeyframeBank
from endomd_batch.slam.motion import interpolate, mean_velocity, scale_motion
from endomd_batch.slam.tracker import DepthView, TrackResult, track
from endomd_batch.splat import Camera


class Mode(Enum):
    TRACKING = "tracking"
    LOST = "lost"


class FramePath(str, Enum):
    """Which path gave a frame its pose (the `path` column of frames.csv)."""

    INIT = "init"
    TRACKED = "tracked"
    RELOCALIZED = "relocalized"
    REANCHORED = "reanchored"
    LOST = "lost"


class MatcherLike(Protocol):
    def match(self, ref: MatchImage, cur: MatchImage) -> Matches: ...

    def descriptor(self, img: MatchImage) -> np.ndarray: ...


@dataclass
class FrameLog:
    frame: int  # original frame index
    position: int  # frame-store position
    gate: bool
    rho: float
    n_valid: int
    relocalized: bool
    keyframe: bool
    track_ms: float
    map_ms: float
    n_static: int
    path: FramePath
    mapped: bool
    transient_fraction: float | None = None  # share of pixels with α^t > 0.5 (None: no field)
    lens_fraction: float | None = None  # share of pixels called lens artefact (None: no evidence)


@dataclass(frozen=True)
class TransientFrame:
    """The transient field's render of one processed frame, in that frame's view."""

    position: int
    frame: int  # original frame index
    alpha: np.ndarray  # (H, W) float32 α^t in [0, 1] (zeros without the transient field)
    rgb: np.ndarray  # (H, W, 3) float32 premultiplied transient colour Î^t
    lens: np.ndarray | None = None  # (H, W) float32 soft lens evidence m_t (None: evidence off)
    lens_mask: np.ndarray | None = None  # (H, W) bool: called lens artefact

    @property
    def mask(self) -> np.ndarray:
        """The transient mask the tool stands behind (the EXR's Y channel): α^t without lens
        evidence; with it, m_t where the evidence calls the pixel lens artefact and 0 elsewhere.
        α^t is the decomposition's explanation of the frame, which absorbs model error too (on a
        clean lens it covers ≈ 15 % of the pixels, README "Lens evidence"): it stays in
        transient_renders.h5 for the composite, but is no claim about the lens."""
        if self.lens is None:
            return self.alpha
        return np.where(self.lens_mask, self.lens, 0.0).astype(np.float32)


@dataclass
class SlamResult:
    poses: np.ndarray  # (N, 4, 4) camera-to-world per processed frame
    frame_index: np.ndarray  # (N,) original indices
    logs: list[FrameLog]
    mapper: StaticMapper
    keyframes: list[int] = field(default_factory=list)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class _Candidate:
    pose: np.ndarray
    result: TrackResult


class SlamSystem:
    def __init__(self, cfg: EndoMDConfig, K: np.ndarray, width: int, height: int,
                 matcher: MatcherLike, device: torch.device | None = None,
                 on_transient: Callable[[TransientFrame], None] | None = None):
        self.cfg = cfg
        self.K = np.asarray(K, np.float64)
        self.matcher = matcher
        self.device = device or resolve_device(cfg.device)
        self.rng = np.random.default_rng(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.camera = Camera.from_K(self.K, width, height)
        self.mapper = StaticMapper(cfg, self.camera, self.device, self.rng)
        self.bank = KeyframeBank(cfg.memory.bank_size, cfg.memory.protect_recent)
        self.mode = Mode.TRACKING
        self.ref: Keyframe | None = None
        self.poses: list[np.ndarray] = []
        self.reliable: list[bool] = []
        self.logs: list[FrameLog] = []
        self.recent_reliable: deque[np.ndarray] = deque(maxlen=cfg.memory.motion_prior_frames + 1)
        self.velocity = np.eye(4)
        self.lost_since: int | None = None  # list index of the first lost frame
        self.chain: list[tuple[int, np.ndarray]] = []  # (list index, pose rel. to chain start)
        self.prev: tuple[MatchImage, DepthView] | None = None
        self.window: deque[MapView] = deque(maxlen=max(cfg.mapping.window_keyframes, 1))
        self.keyframe_positions: list[int] = []
        # α^t of the previous frame, rendered in its view (Eq. 1); None until the field exists
        self.transient_alpha_prev: np.ndarray | None = None
        self.on_transient = on_transient
        le = cfg.decomposition.lens_evidence
        self.lens = LensEvidence(le, self.K, width, height) if le.enabled else None

    # -- helpers ------------------------------------------------------------------------------
    def _track(self, ref_img: MatchImage, ref_depth: DepthView, img: MatchImage,
               dv: DepthView) -> TrackResult:
        m = self.matcher.match(ref_img, img)
        return track(m, dv, ref_depth, self.K, self.cfg.tracking, self.cfg.matching.grid_step_px,
                     transient_alpha=self._tracking_mask())

    def _tracking_mask(self) -> np.ndarray | None:
        """What Eq. 1 down-weights: α^t_{t−1}, and with lens evidence max(m, α^t_{t−1}), m the
        evidence after frame t−1 (an artefact stays at its pixels, so it carries to frame t,
        whose own evidence needs its pose)."""
        if self.lens is None:
            return self.transient_alpha_prev
        m = self.lens.maps.lens
        a = self.transient_alpha_prev
        return m if a is None else np.maximum(a, m)

    def _gate(self, r: TrackResult) -> bool:
        return r.solved and gate(r.rho, r.n_valid, self.cfg.gate)

    def _lost_for(self) -> int:
        return 0 if self.lost_since is None else len(self.poses) - self.lost_since

    def _prior_step(self, k: int) -> np.ndarray:
        """The prior's motion for the k-th frame after the last reliable one (k ≥ 1)."""
        mem = self.cfg.memory
        if k > mem.motion_prior_max_frames:
            return np.eye(4)
        return scale_motion(self.velocity, mem.motion_prior_decay ** (k - 1))

    def _prior_pose(self) -> np.ndarray:
        return self.poses[-1] @ self._prior_step(self._lost_for() + 1)

    def _prior_path(self) -> list[np.ndarray]:
        """Map-search hypotheses: poses along the prior's direction of motion from the last
        reliable pose, out to max(overshoot × the prior's travel, search speed × frames),
        `map_search_spacing_mm` apart (rotation scaled in proportion)."""
        mem = self.cfg.memory
        base_idx = (self.lost_since if self.lost_since is not None else len(self.poses)) - 1
        base = self.poses[base_idx]
        n_frames = len(self.poses) - base_idx  # frames from the last reliable one to now
        v = self.velocity
        speed = float(np.linalg.norm(v[:3, 3]))
        if speed < 1e-3:  # no usable direction: move along the viewing axis
            v, speed = from_rt(np.eye(3), np.array([0.0, 0.0, 1e-3])), 1e-3
        prior_travel = speed * sum(mem.motion_prior_decay ** k for k in range(n_frames))
        reach = max(mem.map_search_overshoot * prior_travel, mem.map_search_speed_mm * n_frames)
        n = int(min(mem.map_search_max_hypotheses, np.ceil(reach / mem.map_search_spacing_mm) + 1))
        return [base @ scale_motion(v, d / speed) for d in np.linspace(0.0, reach, max(n, 2))]

    def _make_keyframe(self, f: Frame, img: MatchImage, pose: np.ndarray) -> Keyframe:
        kf = Keyframe(f.position, pose.copy(), f.rgb, f.depth, f.valid, self.matcher.descriptor(img))
        self.bank.add(kf)
        self.ref = kf
        self.keyframe_positions.append(f.position)
        return kf

    def _needs_keyframe(self, pose: np.ndarray, rho: float) -> bool:
        t = self.cfg.tracking
        rel = inv(self.ref.pose) @ pose
        return (rho < t.keyframe_min_rho
                or np.linalg.norm(rel[:3, 3]) > t.keyframe_max_translation_mm
                or rotation_angle_deg(rel[:3, :3]) > t.keyframe_max_rotation_deg)

    def _map(self, f: Frame, pose: np.ndarray, is_keyframe: bool, static: bool,
             lens: LensMaps | None) -> float:
        """Map the frame (static + its transient set) or, when `static` is False, fit only its
        transient set. Returns ms."""
        t0 = time.perf_counter()
        view = MapView.from_numpy(f.rgb, f.depth, f.valid, pose, self.device, f.position)
        if lens is not None:
            view.with_lens(lens.lens, lens.untrusted)
        if static:
            if lens is not None:
                self.mapper.forget_lens_pixels(
                    lens.lens_mask, self.lens.last_scene, f.position,
                    self.cfg.decomposition.lens_evidence.provisional_window_frames)
            self.mapper.map_frame(view, list(self.window))
            if is_keyframe and self.cfg.mapping.window_keyframes > 0:
                self.window.append(view)
        else:
            self.mapper.fit_transient_only(view)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return (time.perf_counter() - t0) * 1000.0

    def _transient_out(self, f: Frame, lens: LensMaps | None) -> float | None:
        """Hand on the frame's transient render (and lens evidence) to `on_transient`; returns
        the share of pixels with α^t > 0.5, or None without a transient field."""
        tr = self.mapper.transient_render(f.position)
        self.mapper.release_transients(v.position for v in self.window)
        if tr is None and lens is None:
            return None
        h, w = self.camera.height, self.camera.width
        if tr is None:  # lens evidence without the transient field
            alpha = np.zeros((h, w), np.float32)
        else:
            alpha = tr.alpha.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
            self.transient_alpha_prev = alpha
        if self.on_transient is not None:
            rgb = np.zeros((h, w, 3), np.float32) if tr is None else \
                tr.rgb.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
            self.on_transient(TransientFrame(
                f.position, f.index, alpha, rgb,
                None if lens is None else lens.lens, None if lens is None else lens.lens_mask))
        return None if tr is None else float((alpha > 0.5).mean())

    def _track_map_view(self, pose: np.ndarray, img: MatchImage, dv: DepthView) -> _Candidate:
        """Render the static map at `pose` and align the frame's depth to the rendered depth
        (point-to-plane ICP). ρ = ICP inliers / max(overlap, pairs), as for matches."""
        w2c = torch.from_numpy(inv(pose)).to(self.device, torch.float32)
        out = self.mapper.render(w2c)
        depth = out.depth.cpu().numpy().astype(np.float32)
        valid = (out.alpha.cpu().numpy() > self.cfg.memory.render_min_alpha) & (depth > 0)
        mem, trk = self.cfg.memory, self.cfg.tracking
        r = icp_point_to_plane(dv.depth, dv.valid, depth, valid, self.K, np.eye(4),
                               iterations=mem.icp_iterations, step_px=self.cfg.matching.grid_step_px,
                               max_dist_mm=mem.icp_max_distance_mm, inlier_mm=trk.inlier_mm)
        rho = r.n_inliers / max(r.n_overlap, r.n_pairs, 1)
        res = TrackResult(r.T, rho, r.n_pairs, r.n_inliers, r.n_overlap, r.rmse_mm,
                          solved=r.n_pairs >= 6)
        return _Candidate(pose @ r.T, res)

    def _relocalize(self, img: MatchImage, dv: DepthView, search_map: bool) -> _Candidate | None:
        """Eq. 4 over retrieved keyframes — and, when `search_map`, over views rendered from the
        static map along the motion prior's path (after a long blind interval the camera has
        moved on and pre-flush keyframes overlap too little, but the map holds the colon ahead).
        Each map hypothesis is aligned by depth ICP (see _track_map_view)."""
        desc = self.matcher.descriptor(img)
        cands: list[_Candidate] = []
        for kf in self.bank.retrieve(desc, self.cfg.memory.candidates):
            r = self._track(MatchImage(kf.position, kf.rgb), DepthView(kf.depth, kf.valid), img, dv)
            cands.append(_Candidate(kf.pose @ r.T_cur_to_ref, r))
        if search_map and len(self.mapper.field):
            hyps = [self._track_map_view(p, img, dv) for p in self._prior_path()]
            solved = [c for c in hyps if c.result.solved]
            if solved:
                cands.append(max(solved, key=lambda c: c.result.rho))
        good = [c for c in cands if c.result.solved]
        if not good:
            return None
        best = max(good, key=lambda c: c.result.rho)
        return best if self._gate(best.result) else None

    def _fill_lost_interval(self, end: int) -> None:
        """Interpolate the poses of the blind frames between the last reliable one and `end`."""
        start = (self.lost_since or end) - 1
        if start < 0:
            return
        a, b = self.poses[start], self.poses[end]
        n = end - start
        for k in range(start + 1, end):
            self.poses[k] = interpolate(a, b, (k - start) / n)

    def _accept(self, pose: np.ndarray) -> None:
        self.recent_reliable.append(pose.copy())
        self.velocity = mean_velocity(list(self.recent_reliable))

    # -- the loop -----------------------------------------------------------------------------
    def process(self, f: Frame) -> FrameLog:
        t0 = time.perf_counter()
        img = MatchImage(f.position, f.rgb)
        dv = DepthView(f.depth, f.valid)
        memory = self.cfg.memory.enabled
        rho, n_valid, ok, reloc, is_kf = 1.0, int(f.valid.sum()), True, False, False
        if self.ref is None:
            pose, path = np.eye(4), FramePath.INIT
            self._make_keyframe(f, img, pose)
            is_kf = True
        else:
            cand: _Candidate | None = None
            if self.mode is Mode.TRACKING:
                r = self._track(MatchImage(self.ref.position, self.ref.rgb),
                                DepthView(self.ref.depth, self.ref.valid), img, dv)
                cand = _Candidate(self.ref.pose @ r.T_cur_to_ref, r)
                if not memory or self._gate(r):
                    path = FramePath.TRACKED
                else:
                    cand, path = None, FramePath.LOST
            if cand is None and memory:
                # search the map only once the view is usable again: the frame tracks reliably
                # against its predecessor (a blind frame would only waste the renders)
                clean = self._chain_step(img, dv)
                cand = self._relocalize(img, dv, search_map=clean)
                path = FramePath.RELOCALIZED if cand is not None else FramePath.LOST
            if cand is not None:
                pose, rho, n_valid = cand.pose, cand.result.rho, cand.result.n_valid
                reloc = path is FramePath.RELOCALIZED
            else:
                pose, path = self._lost_step(f, img, dv)
                ok = path is FramePath.REANCHORED
                rho, n_valid = self._last_rho, self._last_n_valid
            if path is FramePath.LOST:
                ok = False
        self.poses.append(pose)
        self.reliable.append(ok)
        idx = len(self.poses) - 1
        if ok and path is not FramePath.INIT:
            if self.mode is Mode.LOST:
                self._fill_lost_interval(idx)
                self.mode = Mode.TRACKING
            self.lost_since = None
            self.chain = []
            self._accept(pose)
            if reloc or path is FramePath.REANCHORED or self._needs_keyframe(pose, rho):
                self._make_keyframe(f, img, pose)
                is_kf = True
        elif path is FramePath.INIT:
            self._accept(pose)
        else:
            if self.mode is Mode.TRACKING:
                self.mode = Mode.LOST
                self.lost_since = idx
        if self.device.type == "cuda":  # relocalization renders run asynchronously
            torch.cuda.synchronize(self.device)
        track_ms = (time.perf_counter() - t0) * 1000.0
        mapped = ok or not memory
        lens, map_ms = None, 0.0
        if self.lens is not None:  # evidence from the frame's own pose, only when reliable;
            t_lens = time.perf_counter()  # its time counts as mapping's (map_ms)
            lens = self.lens.update(self.lens.frame(f.position, f.rgb, f.depth, f.valid, pose),
                                    reliable=ok)
            map_ms = (time.perf_counter() - t_lens) * 1000.0
        if mapped or self.mapper.decomposition:
            map_ms += self._map(f, pose, is_kf, static=mapped, lens=lens)
        fraction = self._transient_out(f, lens)
        self.prev = (img, dv)
        log = FrameLog(
            frame=f.index, position=f.position, gate=ok, rho=float(rho), n_valid=int(n_valid),
            relocalized=reloc, keyframe=is_kf, track_ms=track_ms, map_ms=map_ms,
            n_static=len(self.mapper.field), path=path, mapped=mapped,
            transient_fraction=fraction,
            lens_fraction=None if lens is None else float(lens.lens_mask.mean()),
        )
        self.logs.append(log)
        return log

    _last_rho: float = 0.0
    _last_n_valid: int = 0

    def _chain_step(self, img: MatchImage, dv: DepthView) -> bool:
        """Track against the previous frame; extend or reset the chain of mutually reliable
        frames (the re-anchoring candidates). Returns whether this frame joined the chain."""
        idx = len(self.poses)
        self._last_rho, self._last_n_valid = 0.0, 0
        if self.prev is None:
            return False
        r = self._track(self.prev[0], self.prev[1], img, dv)
        self._last_rho, self._last_n_valid = r.rho, r.n_valid
        if not self._gate(r):
            self.chain = []
            return False
        if not self.chain:
            self.chain = [(idx - 1, np.eye(4))]
        self.chain.append((idx, self.chain[-1][1] @ r.T_cur_to_ref))
        return True

    def _lost_step(self, f: Frame, img: MatchImage, dv: DepthView) -> tuple[np.ndarray, FramePath]:
        """Nothing in memory matched: motion prior, or re-anchoring once the chain is long."""
        if len(self.chain) > self.cfg.memory.reanchor_frames:
            # re-anchor: the chain's first frame keeps its motion-prior pose, the rest follow
            # their frame-to-frame motion
            first_idx, _ = self.chain[0]
            anchor = self.poses[first_idx]
            for k, rel in self.chain[1:-1]:
                self.poses[k] = anchor @ rel
            pose = anchor @ self.chain[-1][1]
            rels = [anchor @ rel for _, rel in self.chain]
            self.recent_reliable.clear()
            self.recent_reliable.extend(rels[-(self.cfg.memory.motion_prior_frames + 1):])
            return pose, FramePath.REANCHORED
        return self._prior_pose(), FramePath.LOST

    # -- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the loop needs to continue bit for bit, as tensors and plain values (no
        pickle on load: torch.load(weights_only=True)). Frame images are not stored: they are
        re-read from the frame store by position (see load_state_dict)."""
        t = _tensor
        kf = lambda k: {"position": k.position, "pose": t(k.pose), "descriptor": t(k.descriptor)}  # noqa: E731
        return {
            "n_processed": len(self.logs),
            "mode": self.mode.value,
            "ref": None if self.ref is None else kf(self.ref),
            "bank": {"keyframes": [kf(k) for k in self.bank], "evicted": self.bank.evicted},
            "poses": [t(p) for p in self.poses],
            "reliable": [bool(r) for r in self.reliable],
            "logs": [_log_state(lg) for lg in self.logs],
            "recent_reliable": [t(p) for p in self.recent_reliable],
            "velocity": t(self.velocity),
            "lost_since": self.lost_since,
            "chain": [(int(i), t(p)) for i, p in self.chain],
            "prev": None if self.prev is None else int(self.prev[0].position),
            "window": [(v.position, v.world_to_camera.detach().cpu().clone()) for v in self.window],
            # the window keyframes' lens evidence from their own time (weights their steps)
            "window_lens": [None if v.lens is None else
                            (v.lens.detach().cpu().clone(), v.trust.detach().cpu().clone())
                            for v in self.window],
            "keyframe_positions": [int(p) for p in self.keyframe_positions],
            "transient_alpha_prev": None if self.transient_alpha_prev is None
            else t(self.transient_alpha_prev),
            "last_rho": float(self._last_rho),
            "last_n_valid": int(self._last_n_valid),
            "mapper": self.mapper.state_dict(),
            "lens": None if self.lens is None else self.lens.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict, frame_at: Callable[[int], Frame]) -> None:
        """Restore a state_dict; `frame_at(position)` returns that frame of the same store."""
        n = lambda x: x.numpy().copy()  # noqa: E731
        cache: dict[int, Frame] = {}

        def frame(pos: int) -> Frame:
            if pos not in cache:
                cache[pos] = frame_at(pos)
            return cache[pos]

        def keyframe(d: dict) -> Keyframe:
            f = frame(int(d["position"]))
            return Keyframe(f.position, n(d["pose"]), f.rgb, f.depth, f.valid, n(d["descriptor"]))

        self.mode = Mode(state["mode"])
        kfs = [keyframe(d) for d in state["bank"]["keyframes"]]
        self.bank = KeyframeBank(self.cfg.memory.bank_size, self.cfg.memory.protect_recent)
        self.bank.restore(kfs, int(state["bank"]["evicted"]))
        by_pos = {k.position: k for k in kfs}
        ref = state["ref"]
        self.ref = None if ref is None else by_pos.get(int(ref["position"])) or keyframe(ref)
        self.poses = [n(p) for p in state["poses"]]
        self.reliable = list(state["reliable"])
        self.logs = [_log_from_state(d) for d in state["logs"]]
        self.recent_reliable.clear()
        self.recent_reliable.extend(n(p) for p in state["recent_reliable"])
        self.velocity = n(state["velocity"])
        self.lost_since = state["lost_since"]
        self.chain = [(int(i), n(p)) for i, p in state["chain"]]
        if state["prev"] is None:
            self.prev = None
        else:
            f = frame(int(state["prev"]))
            self.prev = (MatchImage(f.position, f.rgb), DepthView(f.depth, f.valid))
        self.window.clear()
        lens_of = state.get("window_lens") or [None] * len(state["window"])
        for (pos, w2c), lens in zip(state["window"], lens_of):
            f = frame(int(pos))
            view = MapView.from_numpy(f.rgb, f.depth, f.valid, np.eye(4), self.device, f.position)
            view.world_to_camera = w2c.to(self.device)
            if lens is not None:
                view.lens, view.trust = lens[0].to(self.device), lens[1].to(self.device)
            self.window.append(view)
        self.keyframe_positions = list(state["keyframe_positions"])
        a = state["transient_alpha_prev"]
        self.transient_alpha_prev = None if a is None else n(a)
        self._last_rho, self._last_n_valid = float(state["last_rho"]), int(state["last_n_valid"])
        self.mapper.load_state_dict(state["mapper"])
        if self.lens is not None:
            self.lens.load_state_dict(state["lens"], lambda p: (frame(p).rgb, frame(p).depth,
                                                                frame(p).valid))
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])

    def result(self) -> SlamResult:
        return SlamResult(
            poses=np.stack(self.poses) if self.poses else np.zeros((0, 4, 4)),
            frame_index=np.array([lg.frame for lg in self.logs], dtype=np.int64),
            logs=self.logs,
            mapper=self.mapper,
            keyframes=list(self.keyframe_positions),
        )


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a, copy=True))


def _log_state(lg: FrameLog) -> dict:
    return {**dataclasses.asdict(lg), "path": lg.path.value}


def _log_from_state(d: dict) -> FrameLog:
    return FrameLog(**{**d, "path": FramePath(d["path"])})
