"""`coverage_map.png`: the unrolled wall, arc length s left to right, clock angle top (12 o'clock)
to bottom; seen green, not seen pale red, the listed holes dark red with their numbers."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endomd_batch.atomic import write_bytes_atomic
from endomd_batch.coverage.ply_io import SEEN_RGB, UNSEEN_RGB

MAX_WIDTH_PX = 1800
HOLE_RGB = (150, 0, 0)
MARGIN_PX = 28


def render_map(observed: np.ndarray, labels: np.ndarray, s: np.ndarray, cell_deg: float
               ) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the unrolled map."""
    n_rows, n_ang = observed.shape
    px = int(np.clip(MAX_WIDTH_PX // max(n_rows, 1), 1, 6))
    img = np.empty((n_ang, n_rows, 3), np.uint8)
    cells = observed.T
    img[cells] = SEEN_RGB
    img[~cells] = tuple(int(0.5 * c + 0.5 * 255) for c in UNSEEN_RGB)
    img[labels.T > 0] = HOLE_RGB
    img = cv2.resize(img, (n_rows * px, n_ang * 4), interpolation=cv2.INTER_NEAREST)
    canvas = np.full((img.shape[0] + 2 * MARGIN_PX, img.shape[1] + 2 * MARGIN_PX, 3), 255,
                     np.uint8)
    canvas[MARGIN_PX:-MARGIN_PX, MARGIN_PX:-MARGIN_PX] = img
    font = cv2.FONT_HERSHEY_SIMPLEX
    step = 10.0 if s[-1] - s[0] <= 300 else 50.0
    for mark in np.arange(np.ceil(s[0] / step) * step, s[-1] + 1e-9, step):
        x = MARGIN_PX + int((mark - s[0]) / max(s[1] - s[0], 1e-9) * px) if len(s) > 1 else MARGIN_PX
        cv2.line(canvas, (x, MARGIN_PX - 4), (x, MARGIN_PX), (0, 0, 0), 1)
        cv2.putText(canvas, f"{mark:.0f}", (x - 8, MARGIN_PX - 8), font, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for deg in (0, 90, 180, 270):
        y = MARGIN_PX + int(deg / cell_deg * 4)
        cv2.putText(canvas, f"{deg}", (2, y + 4), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(1, int(labels.max()) + 1):
        rows, cols = np.nonzero(labels == k)
        if len(rows) == 0:
            continue
        i = len(rows) // 2
        order = np.lexsort((cols, rows))
        r, c = rows[order[i]], cols[order[i]]
        cv2.putText(canvas, str(k), (MARGIN_PX + r * px, MARGIN_PX + c * 4 + 4), font, 0.35,
                    (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(canvas, "s (mm) along the colon; clock angle (deg) down", (MARGIN_PX,
                canvas.shape[0] - 8), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_map_png(path: Path, observed: np.ndarray, labels: np.ndarray, s: np.ndarray,
                  cell_deg: float) -> None:
    rgb = render_map(observed, labels, s, cell_deg)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding of the coverage map failed")
    write_bytes_atomic(Path(path), buf.tobytes())
