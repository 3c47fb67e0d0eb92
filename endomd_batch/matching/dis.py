"""The built-in, weight-free matcher: DIS optical flow with a forward–backward check.

Frames are turned into CLAHE-equalised greyscale (endoscopic light fall-off makes raw intensity
a poor matching signal), dense DIS flow is computed both ways, and a grid of pixels is kept where
the forward and backward flows agree. The confidence falls off with the disagreement. The global
descriptor is weight-free too: a small gradient-orientation histogram grid of the same greyscale
image (GIST-like), L2-normalised, which is robust to the brightness changes of the light source.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from endomd_batch.matching.base import Matches, MatchImage, init_settings

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class DISMatcher:
    preset: str = "medium"
    grid_step_px: int = 2
    fb_max_px: float = 1.0
    fb_sigma_px: float = 0.5
    clahe_clip: float = 2.0
    clahe_tiles: int = 4
    descriptor_cells: int = 4
    descriptor_bins: int = 8
    name: str = "dis"
    _dis: object = field(default=None, init=False, repr=False)
    _clahe: object = field(default=None, init=False, repr=False)

    def settings_dict(self) -> dict:
        return init_settings(self)

    def _grey(self, rgb: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if self._clahe is None:  # built once: every frame is matched twice or more
            self._clahe = cv2.createCLAHE(clipLimit=self.clahe_clip,
                                          tileGridSize=(self.clahe_tiles, self.clahe_tiles))
        return self._clahe.apply(g)

    def _flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        if self._dis is None:
            self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[self.preset])
        return self._dis.calc(a, b, None)

    def match(self, ref: MatchImage, cur: MatchImage) -> Matches:
        gc, gr = self._grey(cur.rgb), self._grey(ref.rgb)
        h, w = gc.shape
        fwd = self._flow(gc, gr)  # cur pixel u → ref pixel u + fwd(u)
        bwd = self._flow(gr, gc)  # ref pixel → cur pixel
        s = self.grid_step_px
        vs, us = np.mgrid[s // 2 : h : s, s // 2 : w : s]
        us = us.ravel().astype(np.float32)
        vs = vs.ravel().astype(np.float32)
        f = fwd[vs.astype(int), us.astype(int)]
        ur, vr = us + f[:, 0], vs + f[:, 1]
        inside = (ur >= 0) & (vr >= 0) & (ur <= w - 1) & (vr <= h - 1)
        b = cv2.remap(bwd, ur[:, None], vr[:, None], cv2.INTER_LINEAR)[:, 0]
        fb = np.hypot(f[:, 0] + b[:, 0], f[:, 1] + b[:, 1])
        keep = inside & (fb <= self.fb_max_px)
        conf = np.exp(-((fb[keep] / self.fb_sigma_px) ** 2)).astype(np.float32)
        return Matches(
            uv_cur=np.stack([us[keep], vs[keep]], 1),
            uv_ref=np.stack([ur[keep], vr[keep]], 1).astype(np.float32),
            conf=conf,
            n_attempted=int(us.size),
        )

    def descriptor(self, img: MatchImage) -> np.ndarray:
        g = self._grey(img.rgb).astype(np.float32)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        mag = np.hypot(gx, gy)
        ang = (np.arctan2(gy, gx) % np.pi) / np.pi * self.descriptor_bins  # unsigned orientation
        bins = np.minimum(ang.astype(int), self.descriptor_bins - 1)
        c = self.descriptor_cells
        h, w = g.shape
        cell_r = np.minimum((np.arange(h) * c) // h, c - 1)
        cell_c = np.minimum((np.arange(w) * c) // w, c - 1)
        idx = (cell_r[:, None] * c + cell_c[None, :]) * self.descriptor_bins + bins
        hist = np.bincount(idx.ravel(), weights=mag.ravel(), minlength=c * c * self.descriptor_bins)
        hist = np.sqrt(hist)  # Hellinger-style: damps dominant strong edges (fold silhouettes)
        n = np.linalg.norm(hist)
        return (hist / n if n > 0 else hist).astype(np.float32)
