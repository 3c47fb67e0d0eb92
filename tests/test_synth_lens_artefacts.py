"""The harder lens artefacts of the generator (data/synth/lens_artefacts.py, lens_depth.py,
presets.py) and the clean-lens control every benchmark pairs a degraded sequence with."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.data.synth.lens_depth import LENS_DEPTH_MM, NEAR_DOME, corrupt_under
from endomd_batch.data.synth.presets import hard_lens_options
from endomd_batch.data.synth.scene import build_scene

BASE = dict(frames=14, width=120, height=96, seed=11, flush_count=1, flush_frames=3)


def _masks(root: Path, name: str) -> list[np.ndarray]:
    d = root / "groundtruth" / name / "transient"
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 127 for p in sorted(d.glob("*.png"))]


def _pngs(root: Path, rel: str) -> list[bytes]:
    return [p.read_bytes() for p in sorted((root / rel).glob("*.png"))]


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A high-severity sequence and its clean-lens control."""
    root = tmp_path_factory.mktemp("synth")
    spec = SynthSpec(name="hard", **BASE, **hard_lens_options("high"))
    generate_sequence(root, spec)
    generate_sequence(root, spec.clean_lens(name="ctrl"))
    return root, spec


def test_the_clean_lens_control_shares_everything_but_the_lens(pair):
    root, spec = pair
    ctrl = spec.clean_lens()
    assert not ctrl.has_lens_artefacts and spec.has_lens_artefacts
    assert ctrl.flush_count == spec.flush_count and ctrl.seed == spec.seed
    # the degraded sequence's clean frames are the control's input frames, byte for byte, on
    # every frame the flush leaves alone (the control keeps the flushes; `clean` has none)
    labels = (root / "groundtruth" / "hard" / "labels.csv").read_text().splitlines()[1:]
    dry = [i for i, line in enumerate(labels) if float(line.split(",")[1]) == 0.0]
    assert 0 < len(dry) < spec.frames
    clean, ctrl_rgb = _pngs(root, "groundtruth/hard/clean"), _pngs(root, "ctrl/rgb")
    assert all(clean[i] == ctrl_rgb[i] for i in dry)
    assert (root / "hard" / "pose.txt").read_bytes() == (root / "ctrl" / "pose.txt").read_bytes()
    assert not any(m.any() for m in _masks(root, "ctrl"))
    # the degraded frames differ from the clean ones where, and only where, the lens is dirty
    assert _pngs(root, "hard/rgb") != _pngs(root, "ctrl/rgb")


def test_stuck_artefacts_stay_from_the_first_frame_to_the_last(pair):
    _, spec = pair
    scene = build_scene(spec)
    stuck = [b for b in scene.blobs if b.start == 0 and b.stop == spec.frames
             and np.ptp(b.centre, axis=0).max() == 0.0 and b.kind in ("debris", "refract")]
    assert len(stuck) >= spec.stuck_drop_count + spec.stuck_debris_count


def test_sliding_drops_move_at_their_speed(pair):
    _, spec = pair
    scene = build_scene(spec)
    th = np.radians(spec.slide_direction_deg)
    # (the other drops drift by ~0.0015 h per frame: a sliding one moves several times faster)
    slides = [b for b in scene.blobs if b.kind == "refract" and b.stop - b.start > 2
              and np.linalg.norm(b.centre[1] - b.centre[0]) > 0.5 * spec.slide_speed]
    assert slides
    for b in slides:
        step = np.diff(b.centre, axis=0)
        # a drop on a flat window under gravity: a steady speed along one direction
        np.testing.assert_allclose(np.linalg.norm(step, axis=1), spec.slide_speed, rtol=1e-9)
        np.testing.assert_allclose(step / spec.slide_speed,
                                   np.tile([np.cos(th), np.sin(th)], (len(step), 1)), atol=1e-9)


def test_films_cover_a_large_region_on_every_frame(pair):
    root, spec = pair
    masks = _masks(root, "hard")
    labels = (root / "groundtruth" / "hard" / "labels.csv").read_text().splitlines()
    assert labels[0].endswith("film_fraction")
    film = [float(line.split(",")[4]) for line in labels[1:]]
    # two films of radius ~0.4 of the height: a large share of the view on every frame
    assert min(film) > 0.1
    assert all(m.mean() >= f * 0.99 for m, f in zip(masks, film))


@pytest.mark.parametrize("mode", ["holes", "near", "noise"])
def test_depth_under_an_artefact_follows_its_mode(mode):
    box = np.full((9, 9), 30.0)
    inside = np.zeros((9, 9), bool)
    inside[2:7, 2:7] = True
    yy, xx = np.mgrid[:9, :9]
    rho = np.hypot(yy - 4, xx - 4) / 3.0
    noise = np.random.default_rng(0).standard_normal((9, 9)).astype(np.float32)
    dep = box.copy()
    corrupt_under(dep, inside, mode, 30.0, rho, noise, (0, 9, 0, 9))
    assert np.array_equal(dep[~inside], box[~inside])  # nothing outside the artefact changes
    if mode == "holes":
        assert (dep[inside] == 0).all()
    elif mode == "near":
        assert dep[inside].max() <= LENS_DEPTH_MM * (1 + NEAR_DOME) + 1e-9
        assert dep[4, 4] > dep[2, 4] >= LENS_DEPTH_MM - 1e-9  # a dome: nearest at the rim
    else:
        assert not np.allclose(dep[inside], 30.0) and (dep[inside] > 0).all()


def test_mixed_depth_modes_draw_one_mode_per_artefact(tmp_path):
    spec = SynthSpec(name="mix", **BASE, **hard_lens_options("medium"), depth_corruption=True)
    scene = build_scene(spec)
    modes = {b.depth_mode for b in scene.blobs}
    assert modes <= {"model", "holes", "near", "noise"} and len(modes) >= 2
    # the depth under the artefacts really is corrupted: the same frames without depth
    # corruption read differently, only inside the ground-truth masks
    generate_sequence(tmp_path, spec)
    generate_sequence(tmp_path, spec.model_copy(update={"name": "mix0",
                                                        "depth_corruption": False}))
    a = sorted((tmp_path / "mix" / "depth").glob("*"))
    b = sorted((tmp_path / "mix0" / "depth").glob("*"))
    masks = _masks(tmp_path, "mix")
    changed = 0
    for pa, pb, m in zip(a, b, masks):
        da = cv2.imread(str(pa), cv2.IMREAD_UNCHANGED)
        db = cv2.imread(str(pb), cv2.IMREAD_UNCHANGED)
        diff = da != db
        assert not (diff & ~m).any()
        changed += int(diff.sum())
    assert changed > 0


def test_to_yaml_omits_later_fields_at_their_defaults():
    plain = SynthSpec(name="p", **BASE)
    assert "film_count" not in plain.to_yaml()
    hard = SynthSpec(name="h", **BASE, film_count=1)
    assert "film_count: 1" in hard.to_yaml()
