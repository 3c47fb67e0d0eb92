"""Transient masks as EXR: one float32 image per processed frame.

Channel "Y" (luminance: the name OpenEXR readers and OpenCV, which maps a lone Y channel to a
grey image, both take for a single-channel picture) is the transient mask the tool stands
behind, in [0, 1] (slam.system.TransientFrame.mask: α^t; with lens evidence on, m_t where the
evidence calls the pixel lens artefact and 0 elsewhere). With lens evidence on, a second channel
"lens" holds the soft evidence m_t in [0, 1]. OpenCV reads channel Y of such a file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from endomd_batch.atomic import atomic_path
from endomd_batch.errors import InputError

CHANNEL = "Y"
LENS_CHANNEL = "lens"


def mask_name(frame: int) -> str:
    """`NNNN.exr` for an original frame index (at least four digits)."""
    return f"{int(frame):04d}.exr"


def write_alpha_exr(path: str | Path, alpha: np.ndarray, lens: np.ndarray | None = None) -> None:
    """Write (H, W) alpha (and, when given, the soft lens evidence as channel "lens") as float32,
    ZIP-compressed, atomically."""
    channels = {CHANNEL: np.ascontiguousarray(np.asarray(alpha, dtype=np.float32))}
    if lens is not None:
        channels[LENS_CHANNEL] = np.ascontiguousarray(np.asarray(lens, dtype=np.float32))
    for name, a in channels.items():
        if a.ndim != 2 or a.shape != channels[CHANNEL].shape:
            raise InputError(f"{path}: channel {name!r} must be 2-D like the mask, got {a.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, channels) as f:
        f.write(str(tmp))


def read_exr_channels(path: str | Path) -> dict[str, np.ndarray]:
    """Every channel of a mask EXR as (H, W) float32; InputError on an unreadable file."""
    try:
        with OpenEXR.File(str(path)) as f:
            return {k: np.array(c.pixels, dtype=np.float32) for k, c in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain exceptions for unreadable files
        raise InputError(f"{path}: not a readable EXR file ({exc})") from None


def read_alpha_exr(path: str | Path) -> np.ndarray:
    """(H, W) float32 mask (channel Y) of a file written by write_alpha_exr."""
    channels = read_exr_channels(path)
    if CHANNEL not in channels:
        raise InputError(f"{path}: no '{CHANNEL}' channel (has {sorted(channels)})")
    return channels[CHANNEL]
