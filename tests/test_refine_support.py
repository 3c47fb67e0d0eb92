"""Which Gaussians the re-fit prunes (refine/support.py): a wall 20 mm away seen by three frames,
and Gaussians on it, in front of it and under a mask."""

from __future__ import annotations

import numpy as np
import torch

from endomd_batch.refine.refit import carry_corrections
from endomd_batch.refine.support import SupportCounts, add_frame_votes
from endomd_batch.splat import Camera

H, W, FX, Z = 60, 80, 60.0, 20.0
CAM = Camera(W, H, FX, FX, W / 2, H / 2)


def _votes(means: np.ndarray, masked_frames: dict[int, np.ndarray]) -> torch.Tensor:
    m = torch.tensor(means, dtype=torch.float32)
    counts = SupportCounts.zeros(len(m), torch.device("cpu"))
    depth = torch.full((H, W), Z)
    valid = torch.ones((H, W), dtype=torch.bool)
    for t in range(3):
        w2c = torch.eye(4)
        w2c[0, 3] = -0.5 * t  # the camera slides 0.5 mm sideways per frame
        masked = torch.from_numpy(masked_frames.get(t, np.zeros((H, W), bool)))
        add_frame_votes(counts, m, torch.full((len(m),), 0.1), w2c, depth, valid, masked, CAM,
                        0.05)
    return counts.prune_mask()


def test_floaters_go_surface_and_masked_only_gaussians_stay():
    means = np.array([[0.0, 0.0, Z],  # on the wall, unmasked: supported
                      [1.0, 1.0, 10.0],  # 10 mm in front of the wall: every frame sees through
                      [-3.0, -2.0, Z]], np.float32)  # on the wall, but always under a mask
    mask = np.zeros((H, W), bool)
    mask[:, :25] = True  # covers the third Gaussian (u ≈ 31 − 9 = 21 … 22.5) in every frame
    prune = _votes(means, {t: mask for t in range(3)})
    # the floater goes; the masked-only one stays: under an artefact that never moves it is the
    # only thing holding that tissue (removing it leaves a hole)
    assert prune.tolist() == [False, True, False]


def test_a_floater_seen_through_once_is_kept():
    means = np.array([[1.0, 1.0, 10.0]], np.float32)
    mask = np.zeros((H, W), bool)
    mask[:, W // 2:] = True  # the two later frames see it only under a mask: no vote
    prune = _votes(means, {1: mask, 2: mask})
    assert prune.tolist() == [False]  # one see-through vote may be pose or depth-edge noise


def test_carry_corrections_moves_a_blind_interval_with_its_neighbours():
    online = np.stack([np.eye(4) for _ in range(5)])
    for i in range(5):
        online[i, 0, 3] = float(i)
    refined = online.copy()
    refined[0, 1, 3] += 1.0  # the reliable frames 0 and 4 moved by +1 and +3 mm in y
    refined[4, 1, 3] += 3.0
    out = carry_corrections(online, refined, [True, False, False, False, True])
    np.testing.assert_allclose(out[:, 1, 3], [1.0, 1.5, 2.0, 2.5, 3.0], atol=1e-9)
    np.testing.assert_allclose(out[:, 0, 3], online[:, 0, 3], atol=1e-9)
    # at the ends the nearest reliable frame's correction applies
    out = carry_corrections(online, refined, [False, True, False, False, True])
    assert out[0, 1, 3] == refined[1, 1, 3] - online[1, 1, 3] + online[0, 1, 3]
