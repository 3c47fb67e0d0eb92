"""The masks phase of the hindsight pass: streamed forward–backward over each lens interval.

The forward pass scores every frame (refine/evidence.py) and writes its log-likelihood ratio and
forward message to a scratch HDF5 file (float16: log-odds within ±12 keep 0.01 resolution); the
backward pass reads them in reverse and hands each frame's posterior to `emit`. Peak memory is a
window of frames and a few (H, W) arrays, whatever the recording's length.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from endomd_batch.refine.evidence import (
    EvidenceFrame,
    final_mask,
    interval_scores,
    lens_intervals,
    persistence,
)
from endomd_batch.refine.settings import RefineSettings
from endomd_batch.slam.lens_settings import LensEvidenceSettings


@dataclass(frozen=True)
class MaskFrame:
    """The final evidence of one frame."""

    position: int
    lens: np.ndarray  # (H, W) float32 posterior probability of a lens artefact (soft)
    mask: np.ndarray  # (H, W) bool: called (posterior ≥ threshold, rims closed and filled)


def smooth_streamed(llrs: Iterable[np.ndarray], n: int, shape: tuple[int, int],
                    prior: float, switch: float, scratch: Path,
                    tick: Callable[[], None] | None = None
                    ) -> Iterator[tuple[int, np.ndarray]]:
    """Forward–backward over one interval of `n` frames: consumes the per-frame log-likelihood
    ratios in order (forward messages to `scratch`, float16) and yields (i, posterior log-odds)
    from the last frame back to the first. `tick` is called once per frame and pass."""
    prior_lo = np.float32(np.log(prior / (1 - prior)))
    with h5py.File(scratch, "w") as f:
        llr = f.create_dataset("llr", (n, *shape), np.float16, chunks=(1, *shape))
        fwd = f.create_dataset("fwd", (n, *shape), np.float16, chunks=(1, *shape))
        msg = None
        for i, lam in enumerate(llrs):
            msg = lam + (prior_lo if msg is None else persistence(msg, switch))
            np.clip(msg, -12.0, 12.0, out=msg)
            llr[i], fwd[i] = lam, msg
            if tick is not None:
                tick()
        back = np.zeros(shape, np.float32)
        for i in range(n - 1, -1, -1):
            yield i, fwd[i].astype(np.float32) + back
            back = persistence(llr[i].astype(np.float32) + back, switch)
            np.clip(back, -12.0, 12.0, out=back)
            if tick is not None:
                tick()


def decide_masks(reliable: list[bool], build: Callable[[int], EvidenceFrame], K: np.ndarray,
                 shape: tuple[int, int], s: LensEvidenceSettings, r: RefineSettings,
                 scratch: Path, emit: Callable[[MaskFrame], None],
                 progress: Callable[[int, int], None] | None = None) -> int:
    """Decide the masks of every reliable frame; `emit` gets them (any order within an interval,
    intervals in order). Returns how many frames were decided."""
    intervals = lens_intervals(reliable)
    total, done = sum(len(iv) for iv in intervals), [0]
    scratch.parent.mkdir(parents=True, exist_ok=True)

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], 2 * total)

    for iv in intervals:
        for i, post in smooth_streamed(interval_scores(iv, build, K, s, r), len(iv), shape,
                                       s.prior, 1.0 / r.persistence_frames, scratch, tick):
            lens, mask = final_mask(post, s)
            emit(MaskFrame(iv[i], lens, mask))
    scratch.unlink(missing_ok=True)
    return total
