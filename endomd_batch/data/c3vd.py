"""Readers for C3VDv2 (registered layout) and C3VD v1 (flat layout) sequences.

Layouts, encodings and conventions: ../shared/docs/c3vdv2-format.md §2–4.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endomd_batch.errors import InputError

# v2: rgb/NNNN.png, depth/NNNN_depth.tiff, occlusions/NNNN_occlusion.png
_V2_RGB = re.compile(r"^(\d+)\.png$", re.IGNORECASE)
_V2_DEPTH = re.compile(r"^(\d+)_depth\.tiff?$", re.IGNORECASE)
_V2_OCCL = re.compile(r"^(\d+)_occlusion\.(png|tiff?)$", re.IGNORECASE)
# v1: NNNN_color.png (or unpadded N_color.png), NNNN_depth.tiff
_V1_RGB = re.compile(r"^(\d+)_color\.png$", re.IGNORECASE)

RIGIDITY_TOL = 1e-3  # max |RᵀR − I| and |det R − 1| for a pose to count as rigid


@dataclass(frozen=True)
class SequenceFiles:
    """The files of one sequence, one entry per frame, ordered by frame index."""

    root: Path
    layout: str  # "c3vdv2" or "c3vd_v1"
    frame_ids: tuple[int, ...]
    rgb: tuple[Path, ...]
    depth: tuple[Path, ...]
    occlusion: tuple[Path, ...] | None
    pose_path: Path | None

    def __len__(self) -> int:
        return len(self.frame_ids)


def _index_files(folder: Path, pattern: re.Pattern[str]) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    for p in folder.iterdir():
        m = pattern.match(p.name)
        if m:
            idx = int(m.group(1))
            if idx in out:
                raise InputError(f"two files for frame {idx}: {out[idx].name} and {p.name}", folder)
            out[idx] = p
    return out


def _unwrap(seq_dir: Path) -> Path:
    """Some release zips wrap their content in a folder of the same name (c1_cecum_t1_v3)."""
    inner = seq_dir / seq_dir.name
    if not (seq_dir / "rgb").is_dir() and (inner / "rgb").is_dir():
        return inner
    return seq_dir


def _check_contiguous(ids: list[int], what: str, folder: Path) -> None:
    if not ids:
        return
    expected = set(range(ids[0], ids[-1] + 1))
    missing = sorted(expected - set(ids))
    if missing:
        shown = ", ".join(str(m) for m in missing[:5]) + (" …" if len(missing) > 5 else "")
        raise InputError(f"missing {what} frames: {shown}", folder)


def discover_sequence(seq_dir: str | Path) -> SequenceFiles:
    """Find the frames of a C3VDv2 or C3VD v1 sequence folder and check they pair up."""
    seq_dir = Path(seq_dir)
    if not seq_dir.exists():
        raise InputError("sequence folder not found", seq_dir)
    if not seq_dir.is_dir():
        raise InputError("not a folder", seq_dir)
    seq_dir = _unwrap(seq_dir)
    if (seq_dir / "rgb").is_dir():
        layout = "c3vdv2"
        rgb = _index_files(seq_dir / "rgb", _V2_RGB)
        depth = _index_files(seq_dir / "depth", _V2_DEPTH)
        occl = _index_files(seq_dir / "occlusions", _V2_OCCL)
        rgb_dir, depth_dir = seq_dir / "rgb", seq_dir / "depth"
    else:
        layout = "c3vd_v1"
        rgb = _index_files(seq_dir, _V1_RGB)
        depth = _index_files(seq_dir, _V2_DEPTH)
        occl = _index_files(seq_dir, _V2_OCCL)
        rgb_dir = depth_dir = seq_dir
    if not rgb:
        raise InputError(
            "no RGB frames found (expected rgb/NNNN.png or NNNN_color.png)", seq_dir
        )
    if not depth:
        raise InputError(
            "sequence has no depth frames (C3VDv2 screening and deformation videos carry RGB and "
            "poses only; the SLAM needs RGB-D)",
            seq_dir,
        )
    ids = sorted(rgb)
    _check_contiguous(ids, "RGB", rgb_dir)
    missing_depth = [i for i in ids if i not in depth]
    if missing_depth:
        shown = ", ".join(str(m) for m in missing_depth[:5])
        raise InputError(f"missing depth for frames {shown}", depth_dir)
    extra_depth = sorted(set(depth) - set(ids))
    if extra_depth:
        raise InputError(f"depth frame {extra_depth[0]} has no RGB frame", depth_dir)
    pose = seq_dir / "pose.txt"
    occlusion = tuple(occl[i] for i in ids) if all(i in occl for i in ids) else None
    return SequenceFiles(
        root=seq_dir,
        layout=layout,
        frame_ids=tuple(ids),
        rgb=tuple(rgb[i] for i in ids),
        depth=tuple(depth[i] for i in ids),
        occlusion=occlusion,
        pose_path=pose if pose.is_file() else None,
    )


def read_poses(path: str | Path, n_frames: int | None = None) -> np.ndarray:
    """pose.txt → (N, 4, 4) camera-to-world in mm.

    Each line holds 16 numbers (comma or space separated), the matrix in column-major order; a
    leading timestamp (17 numbers) is accepted and dropped. Every matrix must be rigid.
    """
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    except OSError as exc:
        raise InputError(f"cannot read poses ({exc.strerror})", path) from None
    rows = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        fields = [f for f in re.split(r"[,\s]+", line.strip()) if f]
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_float(f))
            raise InputError(f"line {lineno}: not a number: {bad!r}", path) from None
        if len(vals) == 17:
            vals = vals[1:]
        if len(vals) != 16:
            raise InputError(f"line {lineno}: expected 16 numbers, found {len(vals)}", path)
        if not all(np.isfinite(vals)):
            raise InputError(f"line {lineno}: non-finite value", path)
        rows.append(vals)
    if n_frames is not None and len(rows) != n_frames:
        raise InputError(f"has {len(rows)} poses but the sequence has {n_frames} frames", path)
    if not rows:
        raise InputError("no poses", path)
    # column-major: reshape row-major gives the transpose (doc §4)
    poses = np.asarray(rows, dtype=np.float64).reshape(-1, 4, 4).transpose(0, 2, 1).copy()
    for i, T in enumerate(poses):
        R = T[:3, :3]
        orth = np.abs(R.T @ R - np.eye(3)).max()
        det = np.linalg.det(R)
        bottom = np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
        if orth > RIGIDITY_TOL or abs(det - 1.0) > RIGIDITY_TOL or bottom > RIGIDITY_TOL:
            raise InputError(
                f"line {i + 1}: not a rigid transform (|RᵀR−I| = {orth:.2g}, det R = {det:.4f})",
                path,
            )
    return poses


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror})", path) from None


def decode_rgb(data: bytes, path: Path) -> np.ndarray:
    """PNG bytes → (H, W, 3) uint8 RGB."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("corrupt or unreadable image", path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_depth_raw(data: bytes, path: Path) -> np.ndarray:
    """16-bit grey TIFF bytes → (H, W) uint16 raw depth code."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("corrupt or unreadable depth image", path)
    if img.ndim != 2:
        raise InputError(f"depth must be single-channel, found {img.shape[2]} channels", path)
    if img.dtype != np.uint16:
        raise InputError(f"depth must be 16-bit, found {img.dtype}", path)
    return img


def depth_code_to_mm(code: np.ndarray, depth_max_mm: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """C3VD depth code → (z in mm as float32 with 0 where invalid, valid mask).

    z_mm = code / 65535 · 100; code 0 (no hit, corner mask) and 65535 (clipped) are invalid.
    """
    valid = (code > 0) & (code < 65535)
    z = code.astype(np.float32) * np.float32(depth_max_mm / 65535.0)
    z[~valid] = 0.0
    return z, valid
