"""The loop's mutable state in one dataclass, its checkpoint form, the `Outcome` of one frame
that the loop commits to it, and the transition table `next_mode` that the commit follows.

Every field of `LoopState` names the codec that writes it as tensors and plain values and reads
it back (the convention of endomd_batch/checkpoint_codec.py); `encode_state` and `decode_state`
walk the fields, so a field added to the state travels through checkpoints or — without a
codec — fails at the first save instead of silently escaping resume. Frame images are not
stored: they are re-read from the frame store by position (`Restore.frame`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from endomd_batch.checkpoint_codec import (
    ARRAY,
    ARRAY_DEQUE,
    ARRAYS,
    BOOLS,
    INTS,
    OPTIONAL_INT,
    Codec,
    Restore,
    decode_into,
    encode,
    field_codecs,
    optional,
    state_field,
    to_array,
    to_tensor,
)
from endomd_batch.matching.base import MatchImage
from endomd_batch.slam.frame_log import FrameLog, FramePath, log_from_state, log_state
from endomd_batch.slam.mapper import MapView
from endomd_batch.slam.memory import Keyframe, KeyframeBank
from endomd_batch.slam.tracker import DepthView, TrackResult


class Mode(Enum):
    INIT = "init"  # no frame yet: the first one becomes the first keyframe
    TRACKING = "tracking"  # tracking against the reference keyframe
    LOST = "lost"  # the static map is frozen; the pose follows the motion prior


@dataclass(frozen=True)
class Outcome:
    """What a mode's handler decided for one frame (applied by `SlamSystem._commit`)."""

    pose: np.ndarray  # camera-to-world
    path: FramePath
    track: TrackResult | None  # the track that decided it (see FrameLog); None: no track
    reliable: bool
    chain: list[tuple[int, np.ndarray]] | None = None  # the chain after it (None: unchanged)


class Keyframing(Enum):
    """Whether a committed frame becomes a keyframe."""

    ALWAYS = "always"  # the first frame, and a recovered one (a new reference for what follows)
    IF_NEEDED = "if_needed"  # a tracked frame: the keyframe policy decides (ρ, baseline)
    NEVER = "never"  # a lost frame: nothing reliable to keep


@dataclass(frozen=True)
class Transition:
    """What committing one frame does beyond recording its pose: the mode after it, and the
    edits of the trajectory and memory that the change of mode asks for."""

    mode: Mode
    keyframe: Keyframing
    starts_lost: bool = False  # the frame is the first lost one (the blind interval opens)
    fills_blind: bool = False  # recovered: interpolate the blind frames' poses up to this one
    reanchors: bool = False  # the chain's frames take their frame-to-frame poses (`_reanchor`)


# (mode, path) → transition. TRACKING with the gate closed tries to recover within the same
# frame (the TRACKING handler falls through into the LOST one), so it can end RELOCALIZED or
# REANCHORED without a blind interval. A pair not listed is never produced by the handlers.
_TRANSITIONS: dict[tuple[Mode, FramePath], Transition] = {
    (Mode.INIT, FramePath.INIT): Transition(Mode.TRACKING, Keyframing.ALWAYS),
    (Mode.TRACKING, FramePath.TRACKED): Transition(Mode.TRACKING, Keyframing.IF_NEEDED),
    (Mode.TRACKING, FramePath.RELOCALIZED): Transition(Mode.TRACKING, Keyframing.ALWAYS),
    (Mode.TRACKING, FramePath.REANCHORED): Transition(Mode.TRACKING, Keyframing.ALWAYS,
                                                      reanchors=True),
    (Mode.TRACKING, FramePath.LOST): Transition(Mode.LOST, Keyframing.NEVER, starts_lost=True),
    (Mode.LOST, FramePath.RELOCALIZED): Transition(Mode.TRACKING, Keyframing.ALWAYS,
                                                   fills_blind=True),
    (Mode.LOST, FramePath.REANCHORED): Transition(Mode.TRACKING, Keyframing.ALWAYS,
                                                  fills_blind=True, reanchors=True),
    (Mode.LOST, FramePath.LOST): Transition(Mode.LOST, Keyframing.NEVER),
}


def next_mode(mode: Mode, outcome: Outcome) -> Transition:
    """The loop's transition table: what committing `outcome` in `mode` does. A frame is
    reliable exactly when its path is not LOST."""
    t = _TRANSITIONS.get((mode, outcome.path))
    if t is None or outcome.reliable != (outcome.path is not FramePath.LOST):
        raise ValueError(f"no transition from {mode.name} on a {outcome.path.value} frame "
                         f"(reliable={outcome.reliable})")
    return t


def _keyframe_encode(k: Keyframe) -> dict:
    return {"position": int(k.position), "pose": to_tensor(k.pose),
            "descriptor": to_tensor(k.descriptor)}


def _keyframe_decode(d: dict, r: Restore, fresh: Any = None) -> Keyframe:
    f = r.frame(int(d["position"]))
    return Keyframe(f.position, to_array(d["pose"]), f.rgb, f.depth, f.valid,
                    to_array(d["descriptor"]))


def _bank_decode(d: dict, r: Restore, fresh: KeyframeBank) -> KeyframeBank:
    bank = KeyframeBank(fresh.max_size, fresh.protect_recent)
    bank.restore([_keyframe_decode(k, r) for k in d["keyframes"]], int(d["evicted"]))
    return bank


def _views_decode(pos: int, r: Restore) -> tuple[MatchImage, DepthView]:
    f = r.frame(int(pos))
    return MatchImage(f.position, f.rgb), DepthView(f.depth, f.valid)


def _window_encode(window: deque[MapView]) -> list:
    # the window keyframes' lens evidence from their own time (weights their steps)
    return [(v.position, v.world_to_camera.detach().cpu().clone(),
             None if v.lens is None else (v.lens.detach().cpu().clone(),
                                          v.trust.detach().cpu().clone()))
            for v in window]


def _window_decode(d: list, r: Restore, fresh: deque[MapView]) -> deque[MapView]:
    out: deque[MapView] = deque(maxlen=fresh.maxlen)
    for pos, w2c, lens in d:
        f = r.frame(int(pos))
        view = MapView.from_numpy(f.rgb, f.depth, f.valid, np.eye(4), r.device, f.position)
        view.world_to_camera = w2c.to(r.device)
        if lens is not None:
            view.lens, view.trust = lens[0].to(r.device), lens[1].to(r.device)
        out.append(view)
    return out


MODE = Codec(lambda m: m.value, lambda d, r, fresh: Mode(d))
KEYFRAME = Codec(_keyframe_encode, _keyframe_decode)
BANK = Codec(lambda b: {"keyframes": [_keyframe_encode(k) for k in b], "evicted": b.evicted},
             _bank_decode)
LOGS = Codec(lambda logs: [log_state(lg) for lg in logs],
             lambda d, r, fresh: [log_from_state(x) for x in d])
CHAIN = Codec(lambda ch: [(int(i), to_tensor(p)) for i, p in ch],
              lambda d, r, fresh: [(int(i), to_array(p)) for i, p in d])
FRAME_VIEWS = Codec(lambda v: int(v[0].position), lambda d, r, fresh: _views_decode(d, r))
WINDOW = Codec(_window_encode, _window_decode)


@dataclass
class LoopState:
    """Everything of the loop that changes from frame to frame (the mapper, the lens evidence
    and the random generator keep their own state)."""

    bank: KeyframeBank = state_field(BANK)
    recent_reliable: deque[np.ndarray] = state_field(ARRAY_DEQUE)  # poses for the prior
    window: deque[MapView] = state_field(WINDOW)  # the mapping window's keyframe views
    mode: Mode = state_field(MODE, default=Mode.INIT)
    ref: Keyframe | None = state_field(optional(KEYFRAME), default=None)  # reference keyframe
    poses: list[np.ndarray] = state_field(ARRAYS, list)  # camera-to-world per processed frame
    reliable: list[bool] = state_field(BOOLS, list)
    logs: list[FrameLog] = state_field(LOGS, list)
    velocity: np.ndarray = state_field(ARRAY, lambda: np.eye(4))  # mean motion per frame
    lost_since: int | None = state_field(OPTIONAL_INT, default=None)  # index of 1st lost frame
    # (list index, pose relative to the chain's first frame) of mutually reliable frames
    chain: list[tuple[int, np.ndarray]] = state_field(CHAIN, list)
    prev: tuple[MatchImage, DepthView] | None = state_field(optional(FRAME_VIEWS),
                                                             default=None)  # previous frame
    keyframe_positions: list[int] = state_field(INTS, list)
    # α^t of the previous frame, rendered in its view (Eq. 1); None until the field exists
    transient_alpha_prev: np.ndarray | None = state_field(optional(ARRAY), default=None)

    @classmethod
    def fresh(cls, bank: KeyframeBank, prior_frames: int, window_keyframes: int) -> LoopState:
        return cls(bank=bank, recent_reliable=deque(maxlen=prior_frames + 1),
                   window=deque(maxlen=max(window_keyframes, 1)))


def encode_state(state: LoopState) -> dict:
    return encode(state, field_codecs(state))


def decode_state(data: dict, restore: Restore, fresh: LoopState) -> LoopState:
    """The state `data` encodes; `fresh`: a newly built state of the same configuration."""
    return decode_into(fresh, data, field_codecs(fresh), restore)
