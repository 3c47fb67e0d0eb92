"""The hindsight masks (refine/evidence.py, refine/masks.py) on a scene whose answer is known.

The scene: a fronto-parallel textured wall 20 mm away, with one textureless stripe of tissue, and
a camera sliding sideways 0.4 mm per frame (exactly 2 px of flow at fx = 100 px), so the rigid
flow predicts every frame exactly. A flat grey disc sits on the lens from frame `ONSET` on.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endomd_batch.refine.evidence import (
    evidence_frame,
    lens_intervals,
    persistence,
    scene_depth,
)
from endomd_batch.refine.masks import decide_masks, smooth_streamed
from endomd_batch.refine.settings import RefineSettings
from endomd_batch.slam.lens_settings import LensEvidenceSettings

H, W, FX, Z, STEP_PX = 96, 128, 100.0, 20.0, 2
N, ONSET = 24, 6
K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]], np.float64)
BLOB = (48, 36, 11)  # row, column, radius (px): over textured tissue
FLAT = (110, 150)  # canvas columns of the textureless tissue stripe


def _canvas(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random((H, W + STEP_PX * N + 8)).astype(np.float32), (0, 0), 1.5)
    noise = (noise - noise.mean()) / noise.std()
    grey = np.clip(0.5 + 0.18 * noise, 0.05, 0.95)
    grey[:, FLAT[0]:FLAT[1]] = 0.55
    rgb = np.stack([grey, 0.8 * grey, 0.7 * grey], -1)
    return (rgb * 255).astype(np.uint8)


def _blob_mask() -> np.ndarray:
    vv, uu = np.mgrid[:H, :W]
    r, c, rad = BLOB
    return (vv - r) ** 2 + (uu - c) ** 2 <= rad ** 2


def _frame(t: int, canvas: np.ndarray, blob: bool) -> tuple[np.ndarray, np.ndarray]:
    """(rgb, pose) of frame t: the canvas seen at column offset 2t, the disc composited."""
    rgb = canvas[:, STEP_PX * t: STEP_PX * t + W].copy()
    if blob and t >= ONSET:
        rgb[_blob_mask()] = (150, 120, 110)
    pose = np.eye(4)
    pose[0, 3] = t * STEP_PX * Z / FX
    return rgb, pose


def _flat_stripe(t: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    lo, hi = FLAT[0] - STEP_PX * t, FLAT[1] - STEP_PX * t
    m[:, max(lo + 6, 0):max(hi - 6, 0)] = True  # its interior (a patch away from the edges)
    return m


def _run(blob: bool, reliable: list[bool], tmp_path: Path):
    canvas = _canvas()
    s = LensEvidenceSettings(enabled=True)
    r = RefineSettings()
    built: list[int] = []

    def build(pos: int):
        built.append(pos)
        rgb, pose = _frame(pos, canvas, blob)
        return evidence_frame(pos, rgb, np.full((H, W), Z, np.float32), np.ones((H, W), bool),
                              pose, s)

    out: dict[int, np.ndarray] = {}
    decide_masks(reliable, build, K, (H, W), s, r, tmp_path / "ev.h5",
                 lambda mf: out.__setitem__(mf.position, mf.mask))
    return out, built


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_blob_called_from_its_first_frame_and_flat_tissue_is_not(tmp_path):
    masks, _ = _run(True, [True] * N, tmp_path)
    truth = _blob_mask()
    # the first frame the disc is on: only later frames can show it stays put
    # (a band of half a patch along the outline abstains: see refine.evidence.final_mask)
    assert _iou(masks[ONSET], truth) > 0.35
    assert min(_iou(masks[t], truth) for t in range(ONSET, N)) > 0.35
    assert min(_iou(masks[t], truth) for t in range(ONSET + 8, N)) > 0.55
    assert max(int((masks[t] & ~truth).sum()) for t in range(N)) == 0
    # before its onset nothing is called there; the textureless stripe is never called
    assert all(masks[t][truth].mean() < 0.05 for t in range(ONSET))
    assert max(masks[t][_flat_stripe(t)].mean() for t in range(N)) < 0.02


def test_clean_lens_calls_nothing(tmp_path):
    masks, _ = _run(False, [True] * N, tmp_path)
    assert max(m.mean() for m in masks.values()) < 0.01


def test_no_comparison_crosses_a_closed_gate(tmp_path):
    reliable = [True] * N
    for t in (12, 13):  # a flush
        reliable[t] = False
    canvas = _canvas()
    s = LensEvidenceSettings(enabled=True)
    requests: list[tuple[int, int]] = []  # (frame being scored's interval, frame built)
    intervals = lens_intervals(reliable)
    assert intervals == [list(range(12)), list(range(14, N))]

    def build(pos: int):
        requests.append(pos)
        rgb, pose = _frame(pos, canvas, True)
        return evidence_frame(pos, rgb, np.full((H, W), Z, np.float32), np.ones((H, W), bool),
                              pose, s)

    order: list[int] = []
    decide_masks(reliable, build, K, (H, W), s, RefineSettings(), tmp_path / "ev.h5",
                 lambda mf: order.append(mf.position))
    # frames are built interval by interval: every frame of the first before any of the second
    first_of_second = requests.index(14)
    assert set(requests[:first_of_second]) <= set(intervals[0])
    assert set(requests[first_of_second:]) <= set(intervals[1])
    assert sorted(order) == intervals[0] + intervals[1]  # the gate-closed frames are not decided


def test_the_streamed_smoother_gives_the_two_state_chains_exact_posterior(tmp_path):
    """decide_masks' forward–backward (forward messages through float16 HDF5) against the
    exact posterior of a two-state chain computed by brute force, pixel by pixel."""
    rng = np.random.default_rng(3)
    llr = [rng.normal(0, 2, (4, 5)).astype(np.float32) for _ in range(15)]
    s = LensEvidenceSettings(enabled=True)
    switch = 1.0 / RefineSettings().persistence_frames
    got = dict(smooth_streamed(iter(llr), len(llr), (4, 5), s.prior, switch, tmp_path / "x.h5"))
    assert sorted(got) == list(range(len(llr)))
    T = np.array([[1 - switch, switch], [switch, 1 - switch]])
    for v, u in np.ndindex(4, 5):
        lik = np.array([[1.0, np.exp(float(x[v, u]))] for x in llr])  # tissue, lens
        alpha = [np.array([1 - s.prior, s.prior]) * lik[0]]
        for t in range(1, len(llr)):
            alpha.append((alpha[-1] @ T) * lik[t])
        beta = [np.ones(2)]
        for t in range(len(llr) - 1, 0, -1):
            beta.insert(0, T @ (lik[t] * beta[0]))
        exact = [np.log(a[1] * b[1] / (a[0] * b[0])) for a, b in zip(alpha, beta)]
        # float16 messages: log-odds within ±12 to about 0.01
        np.testing.assert_allclose([got[t][v, u] for t in range(len(llr))], exact, atol=0.05)
    # and persistence is the chain's one-step log-odds map
    x = np.float32(1.3)
    p = 1 / (1 + np.exp(-x))
    q = (1 - switch) * p + switch * (1 - p)
    assert persistence(np.array([x]), switch)[0] == pytest.approx(np.log(q / (1 - q)), abs=1e-5)


def test_scene_depth_takes_the_map_where_the_frame_reads_near_or_nothing():
    depth = np.array([[20.0, 2.0, 0.0, 19.5]], np.float32)
    valid = np.array([[True, True, False, True]])
    map_depth = np.full((1, 4), 20.0, np.float32)
    alpha = np.ones((1, 4), np.float32)
    d, v, near = scene_depth(depth, valid, map_depth, alpha, 0.2)
    np.testing.assert_allclose(d, [[20.0, 20.0, 20.0, 19.5]])
    assert v.all() and near.tolist() == [[False, True, False, False]]
    # where the map has nothing, the frame's own reading stands
    d, v, near = scene_depth(depth, valid, map_depth, np.zeros((1, 4), np.float32), 0.2)
    assert not near.any()
    np.testing.assert_allclose(d, depth)
    assert v.tolist() == valid.tolist()
