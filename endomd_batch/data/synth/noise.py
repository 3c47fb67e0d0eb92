"""Deterministic smooth random functions used by the generator (all driven by an explicit rng)."""

from __future__ import annotations

import cv2
import numpy as np


class SmoothNoise1D:
    """A smooth zero-mean function of one variable with unit standard deviation.

    A sum of `n_terms` sinusoids with periods drawn log-uniformly in [min_period, max_period] and
    random phases; defined for any real argument, so it does not depend on sampling density.
    """

    def __init__(self, rng: np.random.Generator, min_period: float, max_period: float,
                 n_terms: int = 5):
        periods = np.exp(rng.uniform(np.log(min_period), np.log(max_period), n_terms))
        self.omega = 2.0 * np.pi / periods
        self.phase = rng.uniform(0.0, 2.0 * np.pi, n_terms)
        self.scale = np.sqrt(2.0 / n_terms)

    def __call__(self, x: np.ndarray | float) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return self.scale * np.sin(np.multiply.outer(x, self.omega) + self.phase).sum(axis=-1)


def lattice(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """Zero-mean, unit-variance random lattice (float32) for cubic value noise."""
    return rng.standard_normal((rows, cols)).astype(np.float32)


def upsampled_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]
                    ) -> np.ndarray:
    """Smooth noise image of `shape` (rows, cols): a random `cells` lattice, cubic-upsampled."""
    grid = lattice(rng, cells[0] + 3, cells[1] + 3)
    big = cv2.resize(grid, (shape[1] + 1, shape[0] + 1), interpolation=cv2.INTER_CUBIC)
    return big[: shape[0], : shape[1]]


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)
