"""`frames.csv`: one row per processed frame (design §4 plus the path each frame took).

The writer takes the SLAM's FrameLogs (or FrameRows); the reader returns FrameRows, typed, so the
stages that read the file use fields rather than its strings. Files of older versions still read:
the columns added since (transient_fraction, lens_fraction, map_*) are None where absent.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from endomd_batch.atomic import write_text_atomic
from endomd_batch.errors import InputError

COLUMNS = ("frame", "gate", "rho", "n_valid", "relocalized", "keyframe", "track_ms", "map_ms",
           "n_static", "path", "mapped", "transient_fraction")


LENS_COLUMN = "lens_fraction"  # share of pixels called lens artefact; only with lens evidence

# the mapper's statistics per frame, last (after the lens column when there is one): static
# Gaussians densified from the frame and removed while mapping it (pruning, and with lens
# evidence the first-sight clean-up), so n_static = previous n_static + added − pruned;
# transient slots recycled while fitting it; Eq. 7–8's loss at the last step. Empty where
# nothing was fitted
MAP_COLUMNS = ("map_added", "map_pruned", "map_recycled", "map_loss")

# columns a file may lack: added after the first version of the file (and lens_fraction, written
# only with lens evidence)
OPTIONAL_COLUMNS = ("transient_fraction", LENS_COLUMN) + MAP_COLUMNS


@dataclass(frozen=True)
class FrameRow:
    """One row of frames.csv as the file keeps it: FrameLog's fields without the store position,
    `path` as the FramePath's value, None for an empty cell or a column the file lacks."""

    frame: int  # original frame index
    gate: bool
    rho: float
    n_valid: int
    relocalized: bool
    keyframe: bool
    track_ms: float
    map_ms: float
    n_static: int
    path: str  # a FramePath value: init, tracked, relocalized, reanchored, lost
    mapped: bool
    transient_fraction: float | None = None
    lens_fraction: float | None = None
    map_added: int | None = None
    map_pruned: int | None = None
    map_recycled: int | None = None
    map_loss: float | None = None


def _flag(text: str) -> bool:
    if text not in ("0", "1"):
        raise ValueError("not 0 or 1")
    return text == "1"


# how each column's cell becomes its field (the inverse of the writer's formats)
_PARSERS: dict[str, Callable[[str], object]] = {
    "frame": int, "gate": _flag, "rho": float, "n_valid": int, "relocalized": _flag,
    "keyframe": _flag, "track_ms": float, "map_ms": float, "n_static": int, "path": str,
    "mapped": _flag, "transient_fraction": float, LENS_COLUMN: float, "map_added": int,
    "map_pruned": int, "map_recycled": int, "map_loss": float}


def _share(x: float | None) -> str:
    return "" if x is None else f"{x:.4f}"


def _count(x: int | None) -> str:
    return "" if x is None else str(int(x))


def _loss(x: float | None) -> str:
    return "" if x is None or x != x else f"{x:.6g}"  # x != x: NaN, no step ran


def write_frames_csv(path: str | Path, logs: Iterable) -> None:
    """Write FrameLogs (or FrameRows: the same bytes back) to `path`, atomically."""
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


def _row(cells: dict, path: Path, line: int) -> FrameRow:
    values = {}
    for name, parse in _PARSERS.items():
        text = cells.get(name)
        if text is None or text == "":
            if name not in OPTIONAL_COLUMNS:
                raise InputError(f"line {line}: no value in column {name}", path)
            values[name] = None
            continue
        try:
            values[name] = parse(text)
        except ValueError:
            kind = {_flag: "0 or 1", int: "a whole number"}.get(parse, "a number")
            raise InputError(f"line {line}: column {name} is {text!r}, not {kind}",
                             path) from None
    return FrameRow(**values)


def read_frames_csv(path: str | Path) -> list[FrameRow]:
    """The rows of a frames.csv; InputError naming the file and line on a cell that does not
    parse or a required column the file lacks."""
    path = Path(path)
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in _PARSERS if c not in OPTIONAL_COLUMNS
                   and c not in (reader.fieldnames or ())]
        if missing:
            raise InputError(f"line 1: no column {', '.join(missing)} in the header", path)
        return [_row(cells, path, reader.line_num) for cells in reader]
