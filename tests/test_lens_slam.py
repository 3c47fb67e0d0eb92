"""Lens evidence inside the SLAM stage: outputs (EXR channels, frames.csv) and exact resume."""

from __future__ import annotations

import dataclasses
import filecmp

import numpy as np
import pytest
import torch
from slamfactory import interrupted_run, reference_fixture, store_fixture

from endomd_batch.config import load_config
from endomd_batch.export.exr import read_exr_channels
from endomd_batch.export.frames_csv import read_frames_csv
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.splat.ply import read_ply

pytestmark = pytest.mark.slow
OVERRIDES = ["device=cpu", "mapping.iterations=3", "render.backend=torch",
             "densify.pixel_stride_px=2", "decomposition.transient_per_frame=60",
             "checkpoint.every_frames=4", "decomposition.lens_evidence.enabled=true"]


store = store_fixture("lens", seed=11, frames=24, flush_frames=4, debris_count=2, width_px=112,
                      height_px=90)
reference = reference_fixture(OVERRIDES)


def test_outputs_carry_the_evidence(reference):
    rows = read_frames_csv(reference / "frames.csv")
    fractions = [r.lens_fraction for r in rows]
    assert all(0.0 <= f <= 1.0 for f in fractions)
    exrs = sorted((reference / "transient").iterdir())
    assert len(exrs) == len(rows)
    for p, row in zip(exrs, rows):
        assert p.name == f"{row.frame:04d}.exr"
        ch = read_exr_channels(p)
        assert set(ch) == {"Y", "lens"}
        # frames.csv's share of pixels called lens is the EXR mask's
        assert abs(row.lens_fraction - float((ch["Y"] > 0).mean())) < 1e-4
        lens = ch["lens"]
        assert 0.0 <= lens.min() and lens.max() <= 1.0
        # the mask the tool stands behind is the evidence where it calls lens, 0 elsewhere
        called = lens >= 0.5
        np.testing.assert_array_equal(ch["Y"][called], lens[called])
        assert not ch["Y"][~called].any()
    # after the first frames the camera has moved: some pixels have left the prior
    lens_last = read_exr_channels(exrs[-1])["lens"]
    prior = load_config(None, OVERRIDES).decomposition.lens_evidence.prior
    assert np.abs(lens_last - prior).max() > prior


def test_resume_with_lens_evidence_equals_an_uninterrupted_run(store, reference, tmp_path,
                                                              one_torch_thread):
    interrupted_run(store, tmp_path, OVERRIDES, stop_after=10)
    res = run_slam_stage(store, tmp_path, load_config(None, OVERRIDES))
    assert res.resumed_from == 8
    assert filecmp.cmp(reference / "trajectory.txt", tmp_path / "trajectory.txt", shallow=False)
    a, b = read_ply(reference / "static_gaussians.ply"), read_ply(tmp_path / "static_gaussians.ply")
    assert torch.equal(a.means, b.means) and torch.equal(a.colors, b.colors)
    for p in sorted((reference / "transient").iterdir()):
        ca, cb = read_exr_channels(p), read_exr_channels(tmp_path / "transient" / p.name)
        for k in ca:
            np.testing.assert_array_equal(ca[k], cb[k])
    fa = [dataclasses.replace(r, track_ms=0.0, map_ms=0.0)
          for r in read_frames_csv(reference / "frames.csv")]
    fb = [dataclasses.replace(r, track_ms=0.0, map_ms=0.0)
          for r in read_frames_csv(tmp_path / "frames.csv")]
    assert fa == fb


def test_evidence_without_the_transient_field(store, tmp_path, one_torch_thread):
    """Decomposition off: the evidence still weights the static map and is exported alone."""
    run_slam_stage(store, tmp_path, load_config(None, OVERRIDES + ["decomposition.enabled=false"]))
    rows = read_frames_csv(tmp_path / "frames.csv")
    assert all(r.transient_fraction is None for r in rows)
    assert all(r.lens_fraction is not None for r in rows)
    exrs = sorted((tmp_path / "transient").iterdir())
    assert len(exrs) == len(rows)
    ch = read_exr_channels(exrs[-1])
    # no transient field: the mask is the evidence where it calls lens, and zero elsewhere
    called = ch["lens"] >= 0.5
    np.testing.assert_array_equal(ch["Y"][called], ch["lens"][called])
    assert not ch["Y"][~called].any()
