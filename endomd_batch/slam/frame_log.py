"""What the loop reports: per frame the path that gave it its pose, its log row (frames.csv) and
the transient render it hands on (the EXR masks); per sequence the `SlamResult`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from endomd_batch.slam.mapper import StaticMapper


class FramePath(str, Enum):
    """Which path gave a frame its pose (the `path` column of frames.csv)."""

    INIT = "init"
    TRACKED = "tracked"
    RELOCALIZED = "relocalized"
    REANCHORED = "reanchored"
    LOST = "lost"


@dataclass
class FrameLog:
    """One row of frames.csv.

    `rho` and `n_valid` are those of the track that decided the frame: the track against the
    reference keyframe (TRACKED), the accepted hypothesis (RELOCALIZED), the step against the
    previous frame that completed the chain (REANCHORED) or, on a LOST frame, the track the gate
    rejected (the reference track in TRACKING mode, else the best relocalization hypothesis).
    The `map_*` fields are the mapper's statistics for the frame (None: nothing was fitted)."""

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
    map_added: int | None = None  # static Gaussians densified from the frame
    map_pruned: int | None = None  # static Gaussians removed: pruning, lens clean-up
    map_recycled: int | None = None  # transient slots recycled while fitting it
    map_loss: float | None = None  # Eq. 7–8 at the last mapping step (NaN: no step ran)


def log_state(lg: FrameLog) -> dict:
    """A FrameLog as plain values (checkpoints)."""
    return {**dataclasses.asdict(lg), "path": lg.path.value}


def log_from_state(d: dict) -> FrameLog:
    return FrameLog(**{**d, "path": FramePath(d["path"])})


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
