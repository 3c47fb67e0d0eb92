"""What a depth sensor or estimator reports under a lens artefact (`depth_corruption_mode`).

C3VDv2's depth is rendered from the model, so it never sees the lens. A depth estimator run on the
recorded frames does, and fails there in a few typical ways, which `depth_corruption` models on
the artefact's own support (the ground-truth mask) and nowhere else:

- `model`: what the optics show — the scene refracted by a drop (its remapped depth), debris at
  lens distance (`LENS_DEPTH_MM`), a film's blurred depth pulled nearer by its haze. The first
  modes of `depth_corruption`, kept byte-identical.
- `holes`: no value (0: "no hit", as the C3VD renderer writes where nothing was hit); ingest and
  the SLAM treat 0 as invalid, so this is the benign failure.
- `near`: spurious depth a few mm from the lens — the estimator locks onto the artefact's surface
  (a drop's dome, the debris' surface): `LENS_DEPTH_MM` at its rim, up to 1.5× at its centre.
- `noise`: the `model` depth with multiplicative estimator noise (`NOISE_REL`, spatially
  correlated: an estimator's errors on a low-texture region are smooth blotches, not speckle).
- `mixed`: one of the four per artefact, drawn from the artefacts' own stream.
"""

from __future__ import annotations

import cv2
import numpy as np

LENS_DEPTH_MM = 2.0  # an artefact's surface seen at the lens (debris under `model`, `near`)
NEAR_DOME = 0.5  # `near`: depth grows to (1 + NEAR_DOME)·LENS_DEPTH_MM at the artefact's centre
NOISE_REL = 0.15  # `noise`: relative std of the estimator's error under an artefact
NOISE_MIN_MM = 0.1  # noise never turns a depth into "no hit"
DEPTH_MODES = ("model", "holes", "near", "noise")
NOISE_CELL_PX = 8  # correlation length of the depth noise's smooth part


def depth_noise(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H, W) float32 zero-mean, ≈ unit-std noise for one frame: smooth blotches plus a little
    per-pixel noise. Drawn for the whole frame, so one artefact switched off does not change the
    noise under another."""
    cells = (height // NOISE_CELL_PX + 2, width // NOISE_CELL_PX + 2)
    smooth = cv2.resize(rng.standard_normal(cells).astype(np.float32), (width, height),
                        interpolation=cv2.INTER_CUBIC)
    fine = rng.standard_normal((height, width)).astype(np.float32)
    return 0.9 * smooth + 0.45 * fine


def near_depth(rho: np.ndarray) -> np.ndarray:
    """`near` depth over an artefact (rho: 0 at its centre, 1 on its outline), mm."""
    cap = np.sqrt(np.clip(1.0 - rho * rho, 0.0, 1.0))
    return LENS_DEPTH_MM * (1.0 + NEAR_DOME * cap)


def corrupt_under(dep: np.ndarray, inside: np.ndarray, mode: str, model, rho: np.ndarray,
                  noise: np.ndarray | None, box: tuple[int, int, int, int]) -> None:
    """Write into `dep` (a view of one artefact's pixel box) what the depth shows on `inside`.

    `model`: the `model`-mode depth, a scalar or an array of the box's shape; `noise`: the
    frame's `depth_noise` (needed for `noise`), `box` = (v0, v1, u0, u1) its slice."""
    if mode == "model":
        dep[inside] = model if np.ndim(model) == 0 else model[inside]
    elif mode == "holes":
        dep[inside] = 0.0
    elif mode == "near":
        dep[inside] = near_depth(rho)[inside]
    elif mode == "noise":
        if noise is None:
            raise ValueError("depth mode 'noise' needs the frame's depth noise")
        v0, v1, u0, u1 = box
        base = np.broadcast_to(np.asarray(model, np.float64), inside.shape)
        noisy = base * (1.0 + NOISE_REL * noise[v0:v1, u0:u1])
        dep[inside] = np.maximum(noisy, NOISE_MIN_MM)[inside]
    else:
        raise ValueError(f"unknown depth mode {mode!r}")


def assign_depth_modes(families: list[list], mode: str, rng: np.random.Generator) -> None:
    """Set every blob's `depth_mode`: `mode` itself, or under `mixed` one of `DEPTH_MODES` per
    blob, each family (a fixed position in `families`) drawing from its own child of `rng`."""
    if mode != "mixed":
        for family in families:
            for blob in family:
                blob.depth_mode = mode
        return
    for family, child in zip(families, rng.spawn(len(families))):
        for blob in family:
            blob.depth_mode = DEPTH_MODES[int(child.integers(len(DEPTH_MODES)))]
