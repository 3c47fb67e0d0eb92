"""SynthSpec validation and the camera it implies."""

from pathlib import Path

import pytest
from pydantic import ValidationError

from endomd_batch.data.synth import SynthSpec, camera_for
from endomd_batch.errors import ConfigError, InputError


def test_defaults_are_a_valid_degraded_sequence():
    spec = SynthSpec()
    assert spec.frames >= 150 and spec.flush_count >= 2 and spec.drops and spec.debris
    assert spec.tags == ["water on lens", "debris on lens", "water jet"]


def test_unknown_key_is_rejected():
    with pytest.raises(ValidationError, match="drop_cnt"):
        SynthSpec(drop_cnt=3)


@pytest.mark.parametrize("name", ["", "../x", ".hidden", "a/b", "groundtruth", "-x", "a b"])
def test_unsafe_names_are_rejected(name):
    with pytest.raises(ValidationError, match="name"):
        SynthSpec(name=name)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"frames": 30, "flush_count": 2, "flush_frames": 15}, "need at least"),
        ({"speed_median_mm": 0.5, "speed_max_mm": 0.3}, "speed_max_mm"),
        ({"flush_travel_mm": 20.0, "flush_frames": 10}, "mm/frame"),
        ({"bend_radius_mm": 40.0, "colon_radius_mm": 30.0}, "too tight"),
        ({"wobble_mm": 6.0, "colon_radius_mm": 8.0}, "wall"),
        ({"drop_radius": 0.0}, "greater than 0"),
        ({"frames": 1}, "greater than or equal to 2"),
    ],
)
def test_inconsistent_settings_are_rejected(kwargs, message):
    with pytest.raises(ValidationError, match=message):
        SynthSpec(**kwargs)


def test_tags_follow_enabled_degradations():
    assert SynthSpec(drops=False, debris=False, flush_count=0).tags == []
    assert SynthSpec(drops=False, flush_count=0).tags == ["debris on lens"]


def test_camera_keeps_c3vd_aspect():
    intr = camera_for(SynthSpec(width=80, height=64))
    assert (intr.width, intr.height) == (80, 64)
    assert intr.a0 == pytest.approx(767.733695862103 * 80 / 1350)
    with pytest.raises(InputError, match="aspect"):
        camera_for(SynthSpec(width=100, height=100))


def test_yaml_round_trip_and_errors(tmp_path: Path):
    spec = SynthSpec(name="s1", frames=40, flush_count=1, flush_frames=5, flush_travel_mm=2.0)
    path = tmp_path / "spec.yaml"
    path.write_text(spec.to_yaml())
    assert SynthSpec.from_yaml(path) == spec
    path.write_text("frames: [1, 2\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        SynthSpec.from_yaml(path)
    path.write_text("frames: 40\nbogus: 1\n")
    with pytest.raises(ConfigError, match="bogus"):
        SynthSpec.from_yaml(path)
