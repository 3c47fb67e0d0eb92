"""The frame's tail: the Stopwatch's named parts and the transient frame handed on."""

from __future__ import annotations

import time

import numpy as np
import torch

from endomd_batch.data.framestore import Frame
from endomd_batch.slam.frame_tail import Stopwatch, covered_fraction, transient_frame
from endomd_batch.slam.lens import LensMaps
from endomd_batch.splat import Camera
from endomd_batch.splat.render import FieldRender

H, W = 4, 5
CAMERA = Camera.from_K(np.array([[5.0, 0, 2.5], [0, 5.0, 2.0], [0, 0, 1]]), W, H)
FRAME = Frame(3, 30, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32),
              np.ones((H, W), bool))


def _lens() -> LensMaps:
    m = np.linspace(0, 1, H * W, dtype=np.float32).reshape(H, W)
    return LensMaps(m, m > 0.5, m, np.zeros((H, W), bool))


def _render() -> FieldRender:
    alpha = torch.linspace(-0.5, 1.5, H * W).reshape(H, W)
    return FieldRender(torch.full((H, W, 3), 2.0), torch.zeros(H, W), torch.zeros(H, W), alpha,
                       torch.zeros(0, dtype=torch.bool))


def test_a_part_timed_twice_adds_up():
    watch = Stopwatch(torch.device("cpu"))
    for _ in range(2):
        with watch.part("map"):
            time.sleep(0.02)
    with watch.part("track"):
        pass
    assert set(watch.ms) == {"map", "track"}
    assert 40.0 <= watch.ms["map"] < 1000.0 and 0.0 <= watch.ms["track"] < 20.0


def test_nothing_is_handed_on_without_a_transient_field_or_lens_evidence():
    assert transient_frame(FRAME, None, None, CAMERA) is None


def test_lens_evidence_alone_hands_on_zero_transients():
    lens = _lens()
    out = transient_frame(FRAME, None, lens, CAMERA)
    assert (out.position, out.frame) == (3, 30)
    assert out.alpha.shape == (H, W) and not out.alpha.any() and not out.rgb.any()
    assert out.lens is lens.lens and out.lens_mask is lens.lens_mask


def test_the_transient_render_is_clamped_to_the_unit_range():
    out = transient_frame(FRAME, _render(), None, CAMERA)
    assert out.alpha.dtype == np.float32 and out.alpha.min() == 0.0 and out.alpha.max() == 1.0
    assert np.all(out.rgb == 1.0) and out.lens is None and out.lens_mask is None
    # α = -0.5 + 2k/19 (before clamping) exceeds 0.5 from k = 10 on: 10 of 20 pixels
    assert covered_fraction(out.alpha) == 0.5
