"""Procedural mucosa albedo: pink-red base, multi-scale variation and a vessel network.

The texture is a function of the wall's texture coordinates (ℓ, arc) in mm, evaluated per pixel
by cubic value noise on random lattices (periodic around the circumference). Detail finer than a
pixel's footprint is faded out (octaves) or widened (vessel lines, area-preserving), so the
texture does not alias or shimmer from frame to frame, at any resolution.
"""

from __future__ import annotations

import cv2
import numpy as np

from endomd_batch.data.synth.noise import lattice

# (wavelength mm, log-albedo amplitude) of the luminance octaves
_OCTAVES = ((8.0, 0.14), (4.0, 0.12), (2.0, 0.10), (1.0, 0.08), (0.5, 0.06), (0.25, 0.05))
_COLOUR_WAVELENGTH_MM = 12.0
# vessel networks: (lattice wavelength mm, line half-width mm, contrast)
_VESSELS = ((6.0, 0.14, 0.9), (2.5, 0.07, 0.7), (1.2, 0.04, 0.5))
_WARP_WAVELENGTH_MM = 6.0
_WARP_MM = 1.5

_BASE = np.array([0.85, 0.20, 0.14], np.float32)  # linear RGB albedo of pink mucosa
_YELLOW = np.array([0.88, 0.34, 0.16], np.float32)
_RED = np.array([0.72, 0.10, 0.08], np.float32)
_VESSEL_ABSORB = np.array([0.25, 0.75, 0.70], np.float32)  # blood absorbs green and blue


class _Field:
    """One cubic value-noise field on a lattice of spacing ≈ `wavelength` mm."""

    def __init__(self, rng: np.random.Generator, wavelength: float, ell0: float, length: float,
                 circumference: float, interpolation: int = cv2.INTER_CUBIC, channels: int = 1):
        self.interpolation = interpolation
        self.n_arc = max(4, int(round(circumference / wavelength)))
        self.step_arc = circumference / self.n_arc
        self.step_ell = wavelength
        self.ell0 = ell0 - 2.0 * wavelength
        rows = int(np.ceil((length + 4.0 * wavelength) / wavelength)) + 2
        self.grid = lattice(rng, rows, self.n_arc)
        if channels > 1:  # independent fields sampled together by one remap
            more = [lattice(rng, rows, self.n_arc) for _ in range(channels - 1)]
            self.grid = np.ascontiguousarray(np.stack([self.grid, *more], axis=-1))

    def __call__(self, ell: np.ndarray, arc: np.ndarray) -> np.ndarray:
        mx = (arc / self.step_arc).astype(np.float32)
        my = ((ell - self.ell0) / self.step_ell).astype(np.float32)
        return cv2.remap(self.grid, mx, my, self.interpolation, borderMode=cv2.BORDER_WRAP)


class MucosaTexture:
    """Albedo of the colon wall as a function of texture coordinates, deterministic from rng."""

    def __init__(self, rng: np.random.Generator, ell_start: float, ell_stop: float,
                 circumference_mm: float):
        length = ell_stop - ell_start
        rngs = rng.spawn(len(_OCTAVES) + len(_VESSELS) + 2)

        def field(i: int, wl: float, interp: int = cv2.INTER_CUBIC) -> _Field:
            return _Field(rngs[i], wl, ell_start, length, circumference_mm, interp)

        self.octaves = [(field(i, wl), wl, amp) for i, (wl, amp) in enumerate(_OCTAVES)]
        k = len(_OCTAVES)
        self.vessels = [(field(k + i, wl), wl, hw, c) for i, (wl, hw, c) in enumerate(_VESSELS)]
        k += len(_VESSELS)
        # smooth, slowly varying fields: bilinear is indistinguishable and faster
        self.colour = field(k, _COLOUR_WAVELENGTH_MM, cv2.INTER_LINEAR)
        self.warp = _Field(rngs[k + 1], _WARP_WAVELENGTH_MM, ell_start, length, circumference_mm,
                           cv2.INTER_LINEAR, channels=2)
        # typical |∇n| of a unit lattice field, per lattice spacing (for the line prefilter)
        self._grad_per_cell = 1.1

    def albedo(self, ell: np.ndarray, arc: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        """Linear RGB albedo, planar (3, …) float32, at (ℓ, arc) for pixels of `footprint_mm`.

        Inputs are 2-D float arrays of one shape (image layout).
        """
        ell = np.ascontiguousarray(ell, dtype=np.float32)
        arc = np.ascontiguousarray(arc, dtype=np.float32)
        f = np.maximum(np.asarray(footprint_mm, dtype=np.float32), 1e-4)
        inv_f = 1.0 / f
        log_lum = np.zeros(ell.shape, np.float32)
        for fld, wl, amp in self.octaves:
            w = np.clip(inv_f * (0.5 * wl) - 1.0, 0.0, 1.0)  # 0 at λ ≤ 2f, 1 at λ ≥ 4f
            if not w.any():
                continue
            log_lum += (amp * w) * fld(ell, arc)
        # domain-warped coordinates make the vessel contours wind and branch organically
        warp = self.warp(ell, arc)
        we = ell + _WARP_MM * warp[..., 0]
        wa = arc + _WARP_MM * warp[..., 1]
        absorb = np.zeros(ell.shape, np.float32)
        f2 = f * f
        for fld, wl, hw, contrast in self.vessels:
            n = fld(we, wa)
            grad = self._grad_per_cell / wl
            tau = hw * grad  # half-width of the line in noise units
            tau_eff2 = tau * tau + (0.25 * grad * grad) * f2
            inv = 1.0 / np.sqrt(tau_eff2)
            n *= inv
            n *= n
            line = cv2.exp(-n) * (contrast * tau) * inv
            np.maximum(absorb, line, out=absorb)
        c = np.clip(0.6 * self.colour(ell, arc), -1.0, 1.0)
        lum = cv2.exp(log_lum)
        out = np.empty((3,) + ell.shape, np.float32)
        pos = c > 0
        ac = np.abs(c)
        for ch in range(3):
            tint = np.where(pos, _YELLOW[ch], _RED[ch]).astype(np.float32)
            base = _BASE[ch] + ac * (tint - _BASE[ch])
            out[ch] = base * lum * (1.0 - absorb * _VESSEL_ABSORB[ch])
        return np.clip(out, 0.0, 1.0, out=out)
