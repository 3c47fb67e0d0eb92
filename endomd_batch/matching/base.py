"""The `Matcher` protocol and the match record every matcher produces."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class MatchImage:
    """What a matcher sees of one frame: RGB (H, W, 3) uint8 and its store position."""

    position: int
    rgb: np.ndarray


@dataclass(frozen=True)
class Matches:
    """Pixel correspondences from the current frame to a reference frame.

    uv_cur, uv_ref: (N, 2) float32 pixel coordinates (column, row; integer = pixel centre);
    conf: (N,) float32 base confidence w_i in [0, 1]; n_attempted: how many samples the matcher
    tried (the grid size for dense matchers), so callers can tell "few matches" from "few tries".
    """

    uv_cur: np.ndarray
    uv_ref: np.ndarray
    conf: np.ndarray
    n_attempted: int

    def __len__(self) -> int:
        return len(self.conf)

    @classmethod
    def empty(cls, n_attempted: int = 0) -> Matches:
        z = np.zeros((0, 2), np.float32)
        return cls(z, z.copy(), np.zeros(0, np.float32), n_attempted)


@runtime_checkable
class Matcher(Protocol):
    """A correspondence source. Implementations must be deterministic for fixed inputs."""

    name: str

    def settings_dict(self) -> dict: ...

    def match(self, ref: MatchImage, cur: MatchImage) -> Matches: ...

    def descriptor(self, img: MatchImage) -> np.ndarray: ...


def matcher_key(m: Matcher) -> str:
    """Identity of a matcher's outputs: its name and settings (the cache is keyed by it)."""
    blob = json.dumps({"name": m.name, "settings": m.settings_dict()}, sort_keys=True)
    return f"{m.name}-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"


def init_settings(matcher: object, exclude: tuple[str, ...] = ()) -> dict:
    """A dataclass matcher's constructor arguments (but `name` and `exclude`) as a dict: the
    settings its outputs depend on, for `settings_dict` (so a new field cannot be forgotten)."""
    skip = {"name", *exclude}
    return {f.name: getattr(matcher, f.name) for f in dataclasses.fields(matcher)
            if f.init and f.name not in skip}
