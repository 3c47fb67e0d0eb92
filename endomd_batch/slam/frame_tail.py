"""The tail of one frame once its pose is committed (`SlamSystem.process`): the lens evidence
updated, the frame mapped, its transient render made into the frame handed on, its log row;
and `Stopwatch`, which times the loop's parts.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.data.framestore import Frame
from endomd_batch.slam.frame_log import FrameLog, FramePath, TransientFrame
from endomd_batch.slam.lens import LensEvidence, LensMaps
from endomd_batch.slam.loop_state import Outcome
from endomd_batch.slam.mapper import COVERED_ALPHA_MIN, MapStats, MapView, StaticMapper
from endomd_batch.splat import Camera
from endomd_batch.splat.render import FieldRender


class Stopwatch:
    """Wall-clock milliseconds of a frame's named parts (a part timed twice adds up). Each part
    ends by synchronizing the device, so the GPU work it launched counts in it."""

    def __init__(self, device: torch.device):
        self.device = device
        self.ms: dict[str, float] = {}

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1000.0


class FrameMapping:
    """Updates the lens evidence and the maps (static field, transient sets, mapping window)
    with one committed frame."""

    def __init__(self, cfg: EndoMDConfig, mapper: StaticMapper, lens: LensEvidence | None,
                 device: torch.device):
        self.mapper = mapper
        self.lens = lens
        self.device = device
        self.keeps_window = cfg.mapping.window_keyframes > 0
        self.provisional_window_frames = \
            cfg.decomposition.lens_evidence.provisional_window_frames

    def update_lens_evidence(self, f: Frame, o: Outcome) -> LensMaps | None:
        """Add the frame to the lens evidence, seen from its own pose, only when it is reliable
        (an unreliable pose would misplace the scene); the maps after it, None with evidence
        off."""
        if self.lens is None:
            return None
        cur = self.lens.frame(f.position, f.rgb, f.depth, f.valid, o.pose) if o.reliable else None
        return self.lens.update(f.position, cur)

    def map_frame(self, f: Frame, pose: np.ndarray, static: bool, lens: LensMaps | None,
                  window: deque[MapView], joins_window: bool) -> MapStats | None:
        """Map the frame (static field + its transient set) or, when `static` is False, fit only
        its transient set (nothing without the transient field). A statically mapped frame that
        `joins_window` (a keyframe) is appended to `window`. Returns the mapper's statistics
        (None: nothing fitted)."""
        if not static and not self.mapper.decomposition:
            return None
        view = MapView.from_numpy(f.rgb, f.depth, f.valid, pose, self.device, f.position)
        if lens is not None:
            view.with_lens(lens.lens, lens.untrusted)
        if not static:
            return self.mapper.fit_transient_only(view)
        forgotten = 0 if lens is None else self.mapper.forget_lens_pixels(
            lens.lens_mask, self.lens.last_scene, f.position, self.provisional_window_frames)
        stats = self.mapper.map_frame(view, list(window))
        if joins_window and self.keeps_window:
            window.append(view)
        # removed while mapping the frame: the first-sight clean-up counts as pruning
        return dataclasses.replace(stats, pruned=stats.pruned + forgotten)


def transient_frame(f: Frame, rendered: FieldRender | None, lens: LensMaps | None,
                    camera: Camera) -> TransientFrame | None:
    """What the frame hands on: its transient render (zeros with lens evidence but no transient
    field) and lens evidence; None with neither."""
    if rendered is None and lens is None:
        return None
    h, w = camera.height, camera.width
    if rendered is None:
        alpha, rgb = np.zeros((h, w), np.float32), np.zeros((h, w, 3), np.float32)
    else:
        alpha = rendered.alpha.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
        rgb = rendered.rgb.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
    return TransientFrame(f.position, f.index, alpha, rgb,
                          None if lens is None else lens.lens,
                          None if lens is None else lens.lens_mask)


@dataclass(frozen=True)
class FrameTailRecord:
    """What the frame's tail reports in its log row."""

    mapped: bool  # the static field was mapped on it (Eq. 5)
    stats: MapStats | None  # None: nothing fitted
    n_static: int  # static Gaussians after it
    transient_fraction: float | None  # share of pixels the transient field covers (None: none)
    lens_fraction: float | None  # share called lens artefact (None: evidence off)


def covered_fraction(alpha: np.ndarray) -> float:
    """The share of pixels a transient render covers."""
    return float((alpha > COVERED_ALPHA_MIN).mean())


def frame_log(f: Frame, o: Outcome, keyframe: bool, tail: FrameTailRecord,
              ms: dict[str, float]) -> FrameLog:
    """The frame's row of frames.csv; `ms`: the Stopwatch's "track" and "map" parts."""
    if o.track is not None:
        rho, n_valid = o.track.rho, o.track.n_valid
    elif o.path is FramePath.INIT:  # the first frame is its own reference
        rho, n_valid = 1.0, int(f.valid.sum())
    else:  # a lost frame without any track to judge
        rho, n_valid = 0.0, 0
    stats = tail.stats
    return FrameLog(
        frame=f.index, position=f.position, gate=o.reliable, rho=float(rho),
        n_valid=int(n_valid), relocalized=o.path is FramePath.RELOCALIZED, keyframe=keyframe,
        track_ms=ms["track"], map_ms=ms["map"], n_static=tail.n_static, path=o.path,
        mapped=tail.mapped, transient_fraction=tail.transient_fraction,
        lens_fraction=tail.lens_fraction,
        map_added=None if stats is None else stats.added,
        map_pruned=None if stats is None else stats.pruned,
        map_recycled=None if stats is None else stats.recycled,
        map_loss=None if stats is None else stats.final_loss,
    )
