"""Writing a synthetic sequence in the C3VDv2 registered layout (format doc §2.2, §3, §4, §6).

Frames go to a hidden staging folder inside the dataset root; `publish` renames the sequence
and its ground truth into place at the end, so readers never see a half-written sequence. The
dataset-level files (camera_intrinsics.txt, the summary sheet) are written atomically under a
lock on the root, so concurrent generators of one root do not lose each other's rows.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import tifffile

from endomd_batch.atomic import write_text_atomic
from endomd_batch.errors import InputError

INTRINSICS_FILE = "camera_intrinsics.txt"
SUMMARY_FILE = "C3VDv2_Data_Summary_Sheet_v1.csv"
GROUNDTRUTH_DIR = "groundtruth"
SUMMARY_COLUMNS = (
    "Colon", "Segment", "Phantom Number", "Video Number ", "Video Name", "Camera Speed",
    "Edge Enhancement", "Brightness", "Debris", "Deformation", "Open End Visible", "Tags",
    "Comments", "Qualitative Score", "Quantitative Score", "Youtube Preview URL ID",
    "Total Frames",
)
DEPTH_MAX_MM = 100.0
# one fixed filter + RLE: ≈2× faster than libpng's adaptive filtering, and smaller on our frames
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
              cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def encode_depth(depth_mm: np.ndarray) -> np.ndarray:
    """C3VD depth encoding: uint16 = 65535·clamp(z/100 mm, 0, 1), rounded; 0 stays 0 (no hit)."""
    z = np.clip(np.asarray(depth_mm, dtype=np.float64) / DEPTH_MAX_MM, 0.0, 1.0)
    out = np.rint(z * 65535.0).astype(np.uint16)
    out[(depth_mm > 0) & (out == 0)] = 1  # a hit never reads as "no hit"
    return out


def decode_depth(value: np.ndarray) -> np.ndarray:
    """mm from the uint16 encoding (0 → 0: no hit)."""
    return np.asarray(value, dtype=np.float64) * (DEPTH_MAX_MM / 65535.0)


def png_bytes(image: np.ndarray) -> bytes:
    """PNG of an (H, W, 3) RGB or (H, W) grey uint8 image."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image, PNG_PARAMS)
    if not ok:  # pragma: no cover - OpenCV fails only on unsupported arrays
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_tiff_bytes(value: np.ndarray) -> bytes:
    """Uncompressed single-strip uint16 grey TIFF, like the C3VD renderer's TinyTIFFWriter."""
    buf = io.BytesIO()
    tifffile.imwrite(buf, value, photometric="minisblack", metadata=None,
                     rowsperstrip=value.shape[0])
    return buf.getvalue()


def pose_line(c2w: np.ndarray) -> str:
    """One pose.txt line: the 4×4 camera-to-world matrix in column-major order (doc §4)."""
    return ",".join(f"{x:.12g}" for x in np.ravel(np.asarray(c2w, dtype=np.float64).T))


def parse_pose_line(line: str) -> np.ndarray:
    return np.array([float(x) for x in line.split(",")], dtype=np.float64).reshape(4, 4).T


def frame_paths(seq_dir: Path, gt_dir: Path, i: int) -> dict[str, Path]:
    n = f"{i:04d}"
    return {
        "rgb": seq_dir / "rgb" / f"{n}.png",
        "depth": seq_dir / "depth" / f"{n}_depth.tiff",
        "occlusion": seq_dir / "occlusions" / f"{n}_occlusion.png",
        "transient": gt_dir / "transient" / f"{n}.png",
        "clean": gt_dir / "clean" / f"{n}.png",
    }


def make_frame_dirs(seq_dir: Path, gt_dir: Path) -> None:
    for p in frame_paths(seq_dir, gt_dir, 0).values():
        p.parent.mkdir(parents=True, exist_ok=True)


@contextlib.contextmanager
def root_lock(root: Path) -> Iterator[None]:
    """Exclusive advisory lock on the dataset root folder (no lock file left behind)."""
    fd = os.open(root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def check_intrinsics(root: Path, text: str) -> None:
    """InputError if the root already holds a different camera (one root = one camera)."""
    path = root / INTRINSICS_FILE
    if path.exists():
        try:
            old = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"cannot read camera intrinsics ({exc.strerror})", path) from None
        if old != text:
            raise InputError(
                "holds a different camera than this sequence's (one dataset root = one camera:"
                " use the same width×height, or another output root)", path)


def check_replaceable(root: Path, name: str) -> None:
    """InputError unless `root/name` is absent or an earlier synthetic sequence (which has
    `groundtruth/<name>/spec.yaml`): a real recording is never overwritten."""
    seq = root / name
    gt = root / GROUNDTRUTH_DIR / name
    for path in (seq, gt):
        if path.is_symlink() or (path.exists() and not path.is_dir()):
            raise InputError("exists and is not a sequence folder", path)
    if seq.exists() and not (gt / "spec.yaml").is_file():
        raise InputError(
            "exists and is not a synthetic sequence (no groundtruth spec.yaml): not replacing it;"
            " choose another name or root", seq)


@contextlib.contextmanager
def staging(root: Path, name: str) -> Iterator[tuple[Path, Path]]:
    """A hidden staging folder in `root` with `seq/` and `gt/`; removed whatever happens."""
    tmp = root / f".synth-{name}.{os.getpid()}.{secrets.token_hex(4)}"
    tmp.mkdir(parents=True)
    try:
        seq, gt = tmp / "seq", tmp / "gt"
        seq.mkdir()
        gt.mkdir()
        yield seq, gt
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def publish(root: Path, name: str, seq_tmp: Path, gt_tmp: Path, intrinsics_text: str,
            summary_row: dict[str, str]) -> tuple[Path, Path]:
    """Move a finished sequence into place (replacing an older one of the same name), write
    the camera file if missing and upsert the summary-sheet row, all under the root lock."""
    seq_dst = root / name
    gt_dst = root / GROUNDTRUTH_DIR / name
    with root_lock(root):
        check_intrinsics(root, intrinsics_text)
        check_replaceable(root, name)
        if not (root / INTRINSICS_FILE).exists():
            write_text_atomic(root / INTRINSICS_FILE, intrinsics_text)
        gt_dst.parent.mkdir(parents=True, exist_ok=True)
        trash = seq_tmp.parent / "replaced"
        trash.mkdir()
        # ground truth first: once the sequence folder appears, everything beside it is there
        for src, dst, tag in ((gt_tmp, gt_dst, "gt"), (seq_tmp, seq_dst, "seq")):
            if dst.exists():
                os.rename(dst, trash / tag)
            os.rename(src, dst)
        upsert_summary(root, summary_row)
    return seq_dst, gt_dst


def upsert_summary(root: Path, row: dict[str, str]) -> None:
    """Insert or replace the row whose Video Name matches, keeping the sheet's column order."""
    path = root / SUMMARY_FILE
    rows: list[dict[str, str]] = []
    if path.exists():
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise InputError(f"cannot read summary sheet ({exc.strerror})", path) from None
        reader = csv.DictReader(io.StringIO(text))
        if tuple(reader.fieldnames or ()) != SUMMARY_COLUMNS:
            raise InputError("is not a C3VDv2 summary sheet (unexpected columns)", path)
        rows = list(reader)
    missing = [c for c in SUMMARY_COLUMNS if c not in row]
    if missing:
        raise ValueError(f"summary row lacks columns {missing}")
    for i, old in enumerate(rows):
        if old["Video Name"] == row["Video Name"]:
            rows[i] = row
            break
    else:
        rows.append(row)
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, out.getvalue())
