"""The loop's transition table, one row per (mode, path) pair, on hand-built outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from endomd_batch.slam.frame_log import FramePath
from endomd_batch.slam.loop_state import Keyframing, Mode, Outcome, Transition, next_mode

INIT, TRACKING, LOST = Mode.INIT, Mode.TRACKING, Mode.LOST
ALWAYS, IF_NEEDED, NEVER = Keyframing.ALWAYS, Keyframing.IF_NEEDED, Keyframing.NEVER
P = FramePath

# mode, path → mode after, keyframing, starts the blind interval, fills it, re-anchors; None: the
# handlers never produce the pair
TABLE = [
    (INIT, P.INIT, (TRACKING, ALWAYS, False, False, False)),
    (INIT, P.TRACKED, None),
    (INIT, P.RELOCALIZED, None),
    (INIT, P.REANCHORED, None),
    (INIT, P.LOST, None),
    (TRACKING, P.INIT, None),
    (TRACKING, P.TRACKED, (TRACKING, IF_NEEDED, False, False, False)),
    # the gate closed and the same frame recovered: nothing blind to fill
    (TRACKING, P.RELOCALIZED, (TRACKING, ALWAYS, False, False, False)),
    (TRACKING, P.REANCHORED, (TRACKING, ALWAYS, False, False, True)),
    (TRACKING, P.LOST, (LOST, NEVER, True, False, False)),
    (LOST, P.INIT, None),
    (LOST, P.TRACKED, None),  # a lost frame is never tracked against the reference
    (LOST, P.RELOCALIZED, (TRACKING, ALWAYS, False, True, False)),
    (LOST, P.REANCHORED, (TRACKING, ALWAYS, False, True, True)),
    (LOST, P.LOST, (LOST, NEVER, False, False, False)),
]


def _outcome(path: FramePath, reliable: bool | None = None) -> Outcome:
    return Outcome(np.eye(4), path, None, path is not P.LOST if reliable is None else reliable)


def test_the_table_covers_every_mode_and_path():
    assert {(m, p) for m, p, _ in TABLE} == {(m, p) for m in Mode for p in FramePath}


@pytest.mark.parametrize("mode, path, expected", TABLE,
                         ids=[f"{m.name}-{p.name}" for m, p, _ in TABLE])
def test_transition(mode, path, expected):
    if expected is None:
        with pytest.raises(ValueError, match="no transition"):
            next_mode(mode, _outcome(path))
        return
    after, keyframe, starts_lost, fills_blind, reanchors = expected
    assert next_mode(mode, _outcome(path)) == Transition(
        after, keyframe, starts_lost=starts_lost, fills_blind=fills_blind, reanchors=reanchors)


@pytest.mark.parametrize("mode, path", [(TRACKING, P.TRACKED), (TRACKING, P.LOST),
                                        (LOST, P.RELOCALIZED), (LOST, P.LOST)])
def test_an_outcome_whose_reliability_contradicts_its_path_is_refused(mode, path):
    with pytest.raises(ValueError, match="reliable"):
        next_mode(mode, _outcome(path, reliable=path is P.LOST))
