"""Readers for C3VDv2 (registered layout) and C3VD v1 (flat layout) sequences.

Layouts, encodings and conventions: ../shared/docs/c3vdv2-format.md §2–4.
"""

from __future__ import annotations

import re
import struct
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endomd_batch.errors import InputError

# v2: rgb/NNNN.png, depth/NNNN_depth.tiff, occlusions/NNNN_occlusion.png
_V2_RGB = re.compile(r"^(\d+)\.png$", re.IGNORECASE)
_V2_DEPTH = re.compile(r"^(\d+)_depth\.tiff?$", re.IGNORECASE)
# v1: NNNN_color.png (or unpadded N_color.png), NNNN_depth.tiff
_V1_RGB = re.compile(r"^(\d+)_color\.png$", re.IGNORECASE)

RIGIDITY_TOL = 1e-3  # max |RᵀR − I| and |det R − 1| for a pose to count as rigid


@dataclass(frozen=True)
class SequenceFiles:
    """The frame files found in one sequence folder, by original frame index.

    Nothing here says the frames are contiguous or pair up: a partial download or a subsampled
    copy holds only some of them. `ingest.select_frames` checks the frames a range selects.
    """

    root: Path
    layout: str  # "c3vdv2" or "c3vd_v1"
    rgb: dict[int, Path]
    depth: dict[int, Path]
    rgb_dir: Path
    depth_dir: Path
    pose_path: Path | None

    @property
    def frame_ids(self) -> tuple[int, ...]:
        """Indices of the frames that have an RGB image, ascending."""
        return tuple(sorted(self.rgb))

    def __len__(self) -> int:
        return len(self.rgb)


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


def discover_sequence(seq_dir: str | Path) -> SequenceFiles:
    """Index the RGB and depth frames of a C3VDv2 or C3VD v1 sequence folder."""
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
        rgb_dir, depth_dir = seq_dir / "rgb", seq_dir / "depth"
    else:
        layout = "c3vd_v1"
        rgb = _index_files(seq_dir, _V1_RGB)
        depth = _index_files(seq_dir, _V2_DEPTH)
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
    pose = seq_dir / "pose.txt"
    return SequenceFiles(
        root=seq_dir,
        layout=layout,
        rgb=rgb,
        depth=depth,
        rgb_dir=rgb_dir,
        depth_dir=depth_dir,
        pose_path=pose if pose.is_file() else None,
    )


def read_poses(path: str | Path) -> np.ndarray:
    """pose.txt → (N, 4, 4) camera-to-world in mm; line i is frame i's pose.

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


class _QuietOpenCV:
    """OpenCV's log level is SILENT while any of our decodes runs (re-entrant, thread-safe).

    OpenCV's decoders write warnings from C++ straight to stderr: libtiff's "ASCII value for
    tag ImageDescription contains null byte" for every real C3VD depth TIFF, "PNG input buffer
    is incomplete" before a truncated PNG returns None. We report a file that fails to decode
    ourselves, in one line; a warning about a file that decodes is not the user's business.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._saved = 0

    def __enter__(self) -> None:
        with self._lock:
            if self._depth == 0:
                self._saved = cv2.utils.logging.getLogLevel()
                cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
            self._depth += 1

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._depth -= 1
            if self._depth == 0:
                cv2.utils.logging.setLogLevel(self._saved)


quiet_opencv = _QuietOpenCV()


def imdecode(data: bytes, flags: int) -> np.ndarray | None:
    """cv2.imdecode without OpenCV's log lines; None when the bytes do not decode."""
    with quiet_opencv:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def decode_bgr(data: bytes, path: Path) -> np.ndarray:
    """PNG bytes → (H, W, 3) uint8 in OpenCV's BGR order."""
    img = imdecode(data, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("corrupt or unreadable image", path)
    return img


# OpenCV ≥ 4.10 decodes straight to RGB (libpng then skips the channel swap it does for BGR)
_IMREAD_COLOR_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def decode_rgb(data: bytes, path: Path) -> np.ndarray:
    """PNG bytes → (H, W, 3) uint8 RGB."""
    if _IMREAD_COLOR_RGB is None:
        return cv2.cvtColor(decode_bgr(data, path), cv2.COLOR_BGR2RGB)
    img = imdecode(data, _IMREAD_COLOR_RGB)
    if img is None:
        raise InputError("corrupt or unreadable image", path)
    return img


# TIFF 6.0 tags. A plain C3VD depth file (TinyTIFFWriter's) is uncompressed 16-bit unsigned grey,
# black is zero, in one strip: BitsPerSample 16 and Photometric 1 are present, and Compression,
# Orientation, SamplesPerPixel, PlanarConfiguration, Predictor and SampleFormat are 1 or absent
# (their baseline default, 1)
_PLAIN_REQUIRED = {258: 16, 262: 1}
_PLAIN_ONE_OR_ABSENT = (259, 274, 277, 284, 317, 339)
_TIFF_WIDTH, _TIFF_HEIGHT, _TIFF_STRIP_OFFSETS, _TIFF_STRIP_BYTES = 256, 257, 273, 279
_TIFF_TILES = (322, 323, 324, 325)
_TIFF_SHORT, _TIFF_LONG = 3, 4


def _tiff_tags(data: bytes) -> tuple[str, dict[int, int | None]] | None:
    """Byte order and first-IFD tags of a TIFF (a tag holding more than one value: None)."""
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None or len(data) < 8:
        return None
    magic, ifd = struct.unpack_from(order + "HI", data, 2)
    if magic != 42 or ifd + 2 > len(data):
        return None
    (n,) = struct.unpack_from(order + "H", data, ifd)
    if ifd + 2 + 12 * n > len(data):
        return None
    tags: dict[int, int | None] = {}
    for k in range(n):
        tag, kind, count, value = struct.unpack_from(order + "HHI4s", data, ifd + 2 + 12 * k)
        single = count == 1 and kind in (_TIFF_SHORT, _TIFF_LONG)
        tags[tag] = struct.unpack_from(order + ("H" if kind == _TIFF_SHORT else "I"),
                                       value)[0] if single else None
    return order, tags


def plain_depth_pixels(data: bytes) -> np.ndarray | None:
    """The (H, W) uint16 pixels of an uncompressed single-strip 16-bit grey TIFF (as C3VD writes
    its depth), read without a decoder (a view of `data` when little-endian); None for any other
    TIFF or anything else, which OpenCV then decodes."""
    parsed = _tiff_tags(data)
    if parsed is None:
        return None
    order, tags = parsed
    w, h = tags.get(_TIFF_WIDTH), tags.get(_TIFF_HEIGHT)
    offset, nbytes = tags.get(_TIFF_STRIP_OFFSETS), tags.get(_TIFF_STRIP_BYTES)
    plain = (all(tags.get(t) == v for t, v in _PLAIN_REQUIRED.items())
             and all(tags.get(t, 1) == 1 for t in _PLAIN_ONE_OR_ABSENT)
             and not any(t in tags for t in _TIFF_TILES))
    if (not plain or not w or not h or offset is None or nbytes != w * h * 2
            or offset + nbytes > len(data)):
        return None
    pixels = np.frombuffer(data, order + "u2", count=w * h, offset=offset).reshape(h, w)
    return pixels if order == "<" else pixels.astype(np.uint16)


def decode_depth_raw(data: bytes, path: Path) -> np.ndarray:
    """16-bit grey TIFF bytes → (H, W) uint16 raw depth code (read-only when read in place)."""
    plain = plain_depth_pixels(data)
    if plain is not None:
        return plain
    img = imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("corrupt or unreadable depth image", path)
    if img.ndim != 2:
        raise InputError(f"depth must be single-channel, found {img.shape[2]} channels", path)
    if img.dtype != np.uint16:
        raise InputError(f"depth must be 16-bit, found {img.dtype}", path)
    return img


# C3VD depth codes (doc §3): z_mm = code / 65535 · 100; 0 = no surface hit or corner mask,
# 65535 = clipped at the range's far end; both are invalid
DEPTH_CODE_CLIPPED = 65535


def depth_mm_per_code(depth_max_mm: float = 100.0) -> float:
    """The depth code's scale: mm per unit (the codes' range 0…65535 spans 0…depth_max_mm)."""
    return depth_max_mm / float(DEPTH_CODE_CLIPPED)
