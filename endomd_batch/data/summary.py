"""The dataset's summary sheet (`C3VDv2_Data_Summary_Sheet_v1.xlsx`, or a CSV with its columns).

Tags are free text in the release (';' or ',' separated, stray spaces, a typo): they are
normalised so that manifests can select sequences by tag (doc §6).
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

from endomd_batch.errors import InputError

SHEET_NAMES = ("C3VDv2_Data_Summary_Sheet_v1.xlsx", "C3VDv2_Data_Summary_Sheet_v1.csv")
REQUIRED_COLUMNS = ("Video Name", "Tags")
_TYPO = {"zizag": "zigzag"}


@dataclass(frozen=True)
class SequenceInfo:
    name: str
    tags: tuple[str, ...]
    total_frames: int | None
    debris: bool | None
    video_number: str | None
    row: dict[str, str] = field(default_factory=dict, compare=False, repr=False)

    @property
    def kind(self) -> str:
        """registered / deformation / screening, from the naming scheme (doc §1)."""
        if "_full_" in self.name:
            return "screening"
        if self.name.endswith("_v4"):
            return "deformation"
        return "registered"


def normalise_tags(text: str | None) -> tuple[str, ...]:
    if not text:
        return ()
    out = []
    for raw in re.split(r"[;,]", str(text)):
        tag = re.sub(r"\s+", " ", raw).strip().lower()
        tag = _TYPO.get(tag, tag)
        if tag and tag not in out:
            out.append(tag)
    return tuple(out)


def _yes_no(val: str | None) -> bool | None:
    v = (val or "").strip().lower()
    return True if v == "yes" else False if v == "no" else None


def _rows_from_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8-sig") as fh:
        return [dict(r) for r in csv.DictReader(fh)]


def _rows_from_xlsx(path: Path) -> list[dict[str, str]]:
    import openpyxl

    try:
        wb = openpyxl.load_workbook(path, read_only=True, data_only=True)
    except Exception as exc:  # openpyxl raises many types for a broken file
        raise InputError(f"cannot read summary sheet ({exc})", path) from None
    ws = wb["release_v1"] if "release_v1" in wb.sheetnames else wb.worksheets[0]
    rows = ws.iter_rows(values_only=True)
    header = next(rows, None)
    if header is None:
        return []
    names = ["" if h is None else str(h) for h in header]
    out = []
    for values in rows:
        if values is None or all(v is None for v in values):
            continue
        out.append({n: "" if v is None else str(v) for n, v in zip(names, values)})
    wb.close()
    return out


def find_summary_sheet(dataset_root: str | Path) -> Path | None:
    root = Path(dataset_root)
    for name in SHEET_NAMES:
        if (root / name).is_file():
            return root / name
    return None


def read_summary_sheet(path: str | Path) -> dict[str, SequenceInfo]:
    """Sheet → {video name: SequenceInfo}."""
    path = Path(path)
    rows = _rows_from_xlsx(path) if path.suffix.lower() == ".xlsx" else _rows_from_csv(path)
    if not rows:
        return {}
    # the release has a trailing space in "Video Number "; match columns on stripped names
    def col(row: dict[str, str], name: str) -> str | None:
        for k, v in row.items():
            if k is not None and k.strip() == name:
                return v
        return None

    missing = [c for c in REQUIRED_COLUMNS if col(rows[0], c) is None]
    if missing:
        raise InputError(f"summary sheet lacks column(s): {', '.join(missing)}", path)
    out: dict[str, SequenceInfo] = {}
    for row in rows:
        name = (col(row, "Video Name") or "").strip()
        if not name:
            continue
        frames = col(row, "Total Frames") or col(row, "Num_frames")
        try:
            n = int(float(frames)) if frames not in (None, "") else None
        except ValueError:
            n = None
        out[name] = SequenceInfo(
            name=name,
            tags=normalise_tags(col(row, "Tags")),
            total_frames=n,
            debris=_yes_no(col(row, "Debris")),
            video_number=(col(row, "Video Number") or "").strip() or None,
            row=row,
        )
    return out
