"""Transient masks as EXR: one single-channel float32 image per processed frame.

The channel is named "Y" (luminance), the name OpenEXR readers and OpenCV (which maps a lone Y
channel to a grey image) both take for a single-channel picture; its value is α^t in [0, 1].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from endomd_batch.atomic import atomic_path
from endomd_batch.errors import InputError

CHANNEL = "Y"


def mask_name(frame: int) -> str:
    """`NNNN.exr` for an original frame index (at least four digits)."""
    return f"{int(frame):04d}.exr"


def write_alpha_exr(path: str | Path, alpha: np.ndarray) -> None:
    """Write (H, W) alpha as float32, ZIP-compressed, atomically."""
    a = np.ascontiguousarray(np.asarray(alpha, dtype=np.float32))
    if a.ndim != 2:
        raise InputError(f"{path}: an alpha mask must be 2-D, got shape {a.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, {CHANNEL: a}) as f:
        f.write(str(tmp))


def read_alpha_exr(path: str | Path) -> np.ndarray:
    """(H, W) float32 alpha of a mask written by write_alpha_exr."""
    try:
        with OpenEXR.File(str(path)) as f:
            channels = f.channels()
            if CHANNEL not in channels:
                raise InputError(f"{path}: no '{CHANNEL}' channel (has {sorted(channels)})")
            return np.array(channels[CHANNEL].pixels, dtype=np.float32)
    except InputError:
        raise
    except Exception as exc:  # OpenEXR raises plain exceptions for unreadable files
        raise InputError(f"{path}: not a readable EXR file ({exc})") from None
