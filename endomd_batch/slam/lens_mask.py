"""The called lens mask from the soft lens evidence m_t: gaps narrower than the NCC's resolution
closed, and the enclosed insides of closed rims filled (a drop's rim is fixed on the lens; its
inside refracts the moving scene, so motion alone does not call it)."""

from __future__ import annotations

import cv2
import numpy as np

from endomd_batch.slam.lens_settings import LensEvidenceSettings


def fill_rims(mask: np.ndarray, max_area_px: int) -> np.ndarray:
    """`mask` with its enclosed holes of at most `max_area_px` pixels filled (a drop's fixed rim
    around its refracting inside). Holes touching the image border are never filled."""
    holes = (~mask).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
    if n <= 1:
        return mask.copy()
    h, w = mask.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    touches = (x == 0) | (y == 0) | (x + bw == w) | (y + bh == h)
    fill = ~touches & (area <= max_area_px)
    fill[0] = False
    return mask | fill[labels]


def complete_mask(m: np.ndarray, s: LensEvidenceSettings) -> tuple[np.ndarray, np.ndarray]:
    """The called mask (m ≥ threshold) with gaps narrower than the NCC's resolution closed and
    enclosed holes filled (a drop's fixed rim around its refracting inside), and the soft
    evidence with each filled inside raised to its rim's mean. Returns (m, mask)."""
    called = m >= s.threshold
    max_area = int(s.fill_max_area_fraction * m.shape[0] * m.shape[1])
    closed = called
    if s.rim_close_px > 1:  # gaps narrower than the NCC's own resolution do not open a rim
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (s.rim_close_px, s.rim_close_px))
        closed = cv2.morphologyEx(called.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
    filled = fill_rims(closed, max_area)
    new = filled & ~called
    if new.any():  # the inside of a closed rim takes the rim's mean evidence
        n, labels = cv2.connectedComponents(filled.astype(np.uint8), connectivity=8)
        sums = np.bincount(labels[called], weights=m[called], minlength=n)
        counts = np.bincount(labels[called], minlength=n)
        rim = (sums / np.maximum(counts, 1)).astype(np.float32)
        m = np.where(new, np.maximum(m, rim[labels]), m)
    return m.astype(np.float32), filled
