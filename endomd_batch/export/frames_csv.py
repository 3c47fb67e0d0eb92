"""`frames.csv`: one row per processed frame (design §4 plus the path each frame took)."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable
from pathlib import Path

from endomd_batch.atomic import write_text_atomic

COLUMNS = ("frame", "gate", "rho", "n_valid", "relocalized", "keyframe", "track_ms", "map_ms",
           "n_static", "path", "mapped", "transient_fraction")


LENS_COLUMN = "lens_fraction"  # share of pixels called lens artefact; only with lens evidence

# the mapper's statistics per frame, last (after the lens column when there is one): static
# Gaussians densified from the frame and removed while mapping it (pruning, and with lens
# evidence the first-sight clean-up), so n_static = previous n_static + added − pruned;
# transient slots recycled while fitting it; Eq. 7–8's loss at the last step. Empty where
# nothing was fitted
MAP_COLUMNS = ("map_added", "map_pruned", "map_recycled", "map_loss")


def _share(x: float | None) -> str:
    return "" if x is None else f"{x:.4f}"


def _count(x: int | None) -> str:
    return "" if x is None else str(int(x))


def _loss(x: float | None) -> str:
    return "" if x is None or x != x else f"{x:.6g}"  # x != x: NaN, no step ran


def write_frames_csv(path: str | Path, logs: Iterable) -> None:
    logs = list(logs)
    lens = any(getattr(lg, LENS_COLUMN, None) is not None for lg in logs)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS + ((LENS_COLUMN,) if lens else ()) + MAP_COLUMNS)
    for lg in logs:
        row = [lg.frame, int(lg.gate), f"{lg.rho:.4f}", lg.n_valid, int(lg.relocalized),
               int(lg.keyframe), f"{lg.track_ms:.1f}", f"{lg.map_ms:.1f}", lg.n_static,
               getattr(lg.path, "value", lg.path), int(lg.mapped), _share(lg.transient_fraction)]
        row += [_share(lg.lens_fraction)] if lens else []
        w.writerow(row + [_count(lg.map_added), _count(lg.map_pruned), _count(lg.map_recycled),
                          _loss(lg.map_loss)])
    write_text_atomic(path, buf.getvalue())


def read_frames_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
