"""Ground truth beside a synthetic dataset (`<dataset_root>/groundtruth/<id>/`), brought to the
frame store's camera: clean frames and transient masks are at the source resolution and omni
camera, so they go through the same omni → pinhole undistortion and downscale as ingest did."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endomd_batch.data.c3vd import decode_rgb
from endomd_batch.data.omni import OmniIntrinsics
from endomd_batch.data.undistort import RemapTables, build_remap, remap_rgb
from endomd_batch.errors import InputError
from endomd_batch.geometry.camera import Camera

GROUNDTRUTH_DIR = "groundtruth"


def default_gt_dir(store_attrs: dict, sequence_id: str) -> Path | None:
    """`<dataset_root>/groundtruth/<id>` next to the source the store was ingested from."""
    src = store_attrs.get("source_path")
    if not src:
        return None
    src = Path(src)
    for name in (src.name, sequence_id):
        cand = src.parent / GROUNDTRUTH_DIR / name
        if cand.is_dir():
            return cand
    return None


def read_labels(path: Path) -> dict[int, dict[str, float]]:
    """labels.csv → {frame index: {column: value}} (every column but `frame` as float)."""
    out: dict[int, dict[str, float]] = {}
    try:
        with open(path, newline="") as fh:
            for lineno, row in enumerate(csv.DictReader(fh), 2):
                try:
                    out[int(row["frame"])] = {k: float(v) for k, v in row.items() if k != "frame"}
                except (KeyError, TypeError, ValueError):
                    raise InputError(f"line {lineno}: expected a frame index and numbers",
                                     path) from None
    except OSError as exc:
        raise InputError(f"cannot read labels ({exc.strerror})", path) from None
    return out


@dataclass
class GroundTruth:
    """What one sequence's ground-truth folder holds, remapped on demand to the store's camera."""

    root: Path
    tables: RemapTables | None
    labels: dict[int, dict[str, float]] | None
    _cache: dict = field(default_factory=dict, repr=False)

    def _path(self, kind: str, index: int) -> Path | None:
        p = self.root / kind / f"{index:04d}.png"
        return p if p.is_file() else None

    def has(self, kind: str) -> bool:
        return (self.root / kind).is_dir() and self.tables is not None

    def clean(self, index: int) -> np.ndarray | None:
        """Clean RGB frame (uint8, store resolution) or None."""
        p = self._path("clean", index)
        if p is None or self.tables is None:
            return None
        return remap_rgb(self._check_size(decode_rgb(p.read_bytes(), p), p), self.tables)

    def transient(self, index: int) -> np.ndarray | None:
        """Ground-truth transient mask (bool, store resolution) or None."""
        p = self._path("transient", index)
        if p is None or self.tables is None:
            return None
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise InputError("corrupt or unreadable mask image", p)
        return remap_rgb(self._check_size(m, p), self.tables) >= 128

    def _check_size(self, img: np.ndarray, path: Path) -> np.ndarray:
        w, h = self.tables.source_size
        if img.shape[:2] != (h, w):
            raise InputError(f"ground truth is {img.shape[1]}x{img.shape[0]} but the frames "
                             f"were {w}x{h}", path)
        return img


def remap_tables_for_store(store) -> RemapTables | None:
    """The undistortion ingest applied, rebuilt from the store's recorded intrinsics."""
    a = store.attrs
    params = a.get("ingest_params") or {}
    intr_d = params.get("intrinsics")
    size = a.get("source_size")
    if not isinstance(intr_d, dict) or not size:
        return None
    intr = OmniIntrinsics(**intr_d)
    w, h = int(size[0]), int(size[1])
    if (intr.width, intr.height) != (w, h):
        intr = intr.scaled(w, h)
    return build_remap(intr, Camera.from_K(store.K, store.width, store.height), None)


def load_groundtruth(gt_dir: Path, store) -> GroundTruth:
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise InputError("ground-truth folder not found", gt_dir)
    labels_path = gt_dir / "labels.csv"
    labels = read_labels(labels_path) if labels_path.is_file() else None
    tables = remap_tables_for_store(store) if store is not None else None
    return GroundTruth(gt_dir, tables, labels)
