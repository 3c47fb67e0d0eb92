"""TUM trajectory files: `timestamp tx ty tz qx qy qz qw`, camera-to-world, mm."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_text_atomic
from endomd_batch.errors import InputError
from endomd_batch.geometry.se3 import matrix_from_quat_wxyz, quat_wxyz_from_matrix


def format_tum(timestamps: np.ndarray, poses_c2w: np.ndarray) -> str:
    if len(timestamps) != len(poses_c2w):
        raise ValueError("one timestamp per pose")
    lines = []
    for ts, T in zip(timestamps, poses_c2w):
        if not np.all(np.isfinite(T)):
            continue  # a non-finite pose is dropped, not written as nan
        w, x, y, z = quat_wxyz_from_matrix(T[:3, :3])
        t = T[:3, 3]
        lines.append(f"{float(ts):.6f} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {x:.9g} {y:.9g} {z:.9g} {w:.9g}")
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, timestamps: np.ndarray, poses_c2w: np.ndarray) -> None:
    write_text_atomic(path, format_tum(timestamps, poses_c2w))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    path = Path(path)
    ts, poses = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        vals = line.split()
        if len(vals) != 8:
            raise InputError(f"line {lineno}: expected 8 values, found {len(vals)}", path)
        t, x, y, z, qx, qy, qz, qw = (float(v) for v in vals)
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat_wxyz([qw, qx, qy, qz])
        T[:3, 3] = [x, y, z]
        ts.append(t)
        poses.append(T)
    return np.asarray(ts), np.stack(poses) if poses else np.zeros((0, 4, 4))
