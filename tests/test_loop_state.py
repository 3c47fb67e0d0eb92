"""The loop state's checkpoint form: every field travels, and a field without a codec fails."""

from __future__ import annotations

import dataclasses
import io
from collections import deque

import numpy as np
import pytest
import torch

from endomd_batch.data.framestore import Frame
from endomd_batch.matching.base import MatchImage
from endomd_batch.slam.frame_log import FrameLog, FramePath
from endomd_batch.slam.loop_state import LoopState, Mode, Restore, decode_state, encode_state
from endomd_batch.slam.mapper import MapView
from endomd_batch.slam.memory import Keyframe, KeyframeBank
from endomd_batch.slam.tracker import DepthView

H, W = 6, 8
CPU = torch.device("cpu")


def _frame(pos: int) -> Frame:
    rng = np.random.default_rng(pos)
    return Frame(pos, 100 + pos, rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                 rng.random((H, W), dtype=np.float32) * 50, rng.random((H, W)) > 0.2)


def _pose(k: float) -> np.ndarray:
    p = np.eye(4)
    p[:3, 3] = [k, 2 * k, -k]
    return p


def _keyframe(pos: int) -> Keyframe:
    f = _frame(pos)
    return Keyframe(pos, _pose(pos), f.rgb, f.depth, f.valid, np.arange(4.0) + pos)


def _view(pos: int, with_lens: bool) -> MapView:
    f = _frame(pos)
    v = MapView.from_numpy(f.rgb, f.depth, f.valid, _pose(pos), CPU, pos)
    if with_lens:
        v.with_lens(np.full((H, W), 0.25, np.float32), np.full((H, W), 0.5, np.float32))
    return v


def _log(pos: int) -> FrameLog:
    return FrameLog(pos + 100, pos, False, 0.125, 7, False, True, 1.5, 2.5, 40,
                    FramePath.LOST, False, 0.5, None, 3, 1, 2, 0.03125)


def _samples() -> dict:
    """A value other than the fresh one for every field of the loop state."""
    bank = KeyframeBank(4, 1)
    bank.restore([_keyframe(0), _keyframe(3)], evicted=2)
    return {
        "bank": bank,
        "recent_reliable": deque([_pose(1), _pose(2)], maxlen=3),
        "window": deque([_view(0, False), _view(3, True)], maxlen=2),
        "mode": Mode.LOST,
        "ref": _keyframe(3),
        "poses": [_pose(k) for k in range(5)],
        "reliable": [True, True, True, False, False],
        "logs": [_log(3), _log(4)],
        "velocity": _pose(0.5),
        "lost_since": 3,
        "chain": [(3, np.eye(4)), (4, _pose(0.25))],
        "prev": (MatchImage(4, _frame(4).rgb), DepthView(_frame(4).depth, _frame(4).valid)),
        "keyframe_positions": [0, 3],
        "transient_alpha_prev": np.full((H, W), 0.75, np.float32),
    }


def _fresh() -> LoopState:
    return LoopState.fresh(KeyframeBank(4, 1), prior_frames=2, window_keyframes=2)


def _same(a, b) -> bool:
    """Equality of loop-state values, field by field, arrays and tensors by content."""
    if a is None or b is None:
        return a is b
    if isinstance(a, (np.ndarray, torch.Tensor)) or isinstance(b, (np.ndarray, torch.Tensor)):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, KeyframeBank):
        return a.evicted == b.evicted and _same(list(a), list(b))
    if isinstance(a, deque):
        return a.maxlen == b.maxlen and _same(list(a), list(b))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    return a == b


def test_every_field_of_the_loop_state_survives_a_checkpoint():
    samples = _samples()
    names = {f.name for f in dataclasses.fields(LoopState)}
    # a field added to the loop state needs a sample here, and must then round-trip below
    assert set(samples) == names, f"no sample for {sorted(names - set(samples))}"
    state = LoopState(**samples)
    fresh = _fresh()
    for name in names:  # each sample differs from the fresh value, so restoring is visible
        assert not _same(getattr(state, name), getattr(fresh, name)), name
    buf = io.BytesIO()
    torch.save(encode_state(state), buf)
    buf.seek(0)
    data = torch.load(buf, weights_only=True)  # tensors and plain values only: no pickle
    back = decode_state(data, Restore(_frame, CPU), fresh)
    for name in names:
        assert _same(getattr(back, name), getattr(state, name)), name


def test_frames_are_read_once_per_position_on_restore():
    reads: list[int] = []

    def frame_at(pos: int) -> Frame:
        reads.append(pos)
        return _frame(pos)

    decode_state(encode_state(LoopState(**_samples())), Restore(frame_at, CPU), _fresh())
    assert sorted(reads) == sorted(set(reads)) == [0, 3, 4]


def test_a_field_without_a_codec_fails_at_the_first_save():
    Extended = dataclasses.make_dataclass(
        "Extended", [("uncovered", int, dataclasses.field(default=0))], bases=(LoopState,))
    with pytest.raises(TypeError, match="uncovered"):
        encode_state(Extended(**_samples()))


def test_a_checkpoint_of_another_loop_state_is_refused():
    data = encode_state(LoopState(**_samples()))
    del data["chain"]
    with pytest.raises(ValueError, match="chain"):
        decode_state(data, Restore(_frame, CPU), _fresh())


def test_numpy_scalars_in_the_state_load_without_pickle():
    """weights_only loading refuses numpy scalars: the codecs write Python values."""
    samples = _samples()
    samples.update(lost_since=np.int64(3), keyframe_positions=[np.int64(0), np.int64(3)],
                   reliable=[np.bool_(True)] * 5)
    buf = io.BytesIO()
    torch.save(encode_state(LoopState(**samples)), buf)
    buf.seek(0)
    back = decode_state(torch.load(buf, weights_only=True), Restore(_frame, CPU), _fresh())
    assert back.lost_since == 3 and back.keyframe_positions == [0, 3]
    assert back.reliable == [True] * 5
