"""A tiny C3VDv2-layout sequence of a textured slanted plane, written in a few milliseconds.

For ingest and bad-input tests; the full synthetic colon generator lives in data.synth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endomd_batch.data.omni import C3VDV2_INTRINSICS, format_intrinsics, unproject

STEP_MM = 0.3  # camera moves along +z by this much per frame
PLANE_Z0_MM = 40.0
PLANE_SLOPE = 0.2  # z_w = Z0 + slope · x_w


def plane_frame(intr, i: int) -> tuple[np.ndarray, np.ndarray]:
    """RGB (uint8) and z-depth (mm) of frame i seen through the omni camera."""
    vv, uu = np.meshgrid(np.arange(intr.height), np.arange(intr.width), indexing="ij")
    r = unproject(intr, uu, vv)
    t = (PLANE_Z0_MM - STEP_MM * i) / (r[..., 2] - PLANE_SLOPE * r[..., 0])
    p = r * t[..., None]
    xw, yw = p[..., 0], p[..., 1]
    rgb = np.stack(
        [
            128 + 100 * np.sin(xw * 0.9) * np.cos(yw * 0.7),
            90 + 60 * np.sin(yw * 1.3 + 1.0),
            70 + 50 * np.cos(xw * 1.7 - yw * 0.5),
        ],
        -1,
    ).clip(0, 255).astype(np.uint8)
    return rgb, p[..., 2]


def write_plane_sequence(
    root: Path, name: str = "plane_000", n: int = 6, width: int = 80, height: int = 64,
    layout: str = "v2", padded: bool = True,
) -> Path:
    intr = C3VDV2_INTRINSICS.scaled(width, height)
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera_intrinsics.txt").write_text(format_intrinsics(intr))
    seq = root / name
    if layout == "v2":
        for sub in ("rgb", "depth", "occlusions"):
            (seq / sub).mkdir(parents=True, exist_ok=True)
    else:
        seq.mkdir(parents=True, exist_ok=True)
    poses = []
    for i in range(n):
        rgb, z = plane_frame(intr, i)
        code = np.clip(np.rint(z / 100.0 * 65535), 0, 65535).astype(np.uint16)
        tag = f"{i:04d}" if padded else str(i)
        if layout == "v2":
            cv2.imwrite(str(seq / "rgb" / f"{tag}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(seq / "depth" / f"{tag}_depth.tiff"), code)
        else:
            cv2.imwrite(str(seq / f"{tag}_color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(seq / f"{i:04d}_depth.tiff"), code)
        T = np.eye(4)
        T[2, 3] = STEP_MM * i
        poses.append(",".join(repr(float(x)) for x in T.T.ravel()))
    (seq / "pose.txt").write_text("\n".join(poses) + "\n")
    return seq
