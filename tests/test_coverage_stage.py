"""The coverage stage in `process` (slow: a real run of a tiny synthetic sequence): its outputs
in the contract, ingest keeping the dataset's coverage mesh, the figures against both truths in
metrics.json and summary.csv, the report's section, a rerun that redoes only a damaged output to
the same bytes, and a disabled stage removing what an earlier run wrote."""

from __future__ import annotations

import csv
import json
import os
import shutil
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
import yaml
from cohortfactory import write_cohort

from endomd_batch.coverage.compute import recorded_grid
from endomd_batch.coverage.obj_io import read_coverage_obj
from endomd_batch.coverage.ply_io import read_coverage_ply
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.outputs_contract import SequenceOutputs

pytestmark = pytest.mark.slow
ENV = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", COLUMNS="200")


def _process(manifest, *args):
    return subprocess.run([sys.executable, "-m", "endomd_batch", "process", str(manifest), *args],
                          capture_output=True, text=True, env=ENV, timeout=600)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("coverage")
    data = tmp / "data"
    # the camera must travel past the reach of its first views, or nothing beside the path is
    # ever seen: 48 frames at 0.35 mm
    generate_sequence(data, SynthSpec(name="cov_000", frames=48, width=160, height=128, seed=3,
                                      speed_median_mm=0.35, speed_max_mm=0.5, flush_count=1,
                                      flush_frames=5, drop_count=1, debris_count=1), workers=1)
    ids = ["cov_000"]
    manifest = write_cohort(tmp, data, ids, extra={"overrides": {"ingest.width_px": 120,
                                                                 "ingest.height_px": 96}})
    res = _process(manifest)
    assert res.returncode == 0, res.stderr[-3000:]
    return tmp, data, manifest, SequenceOutputs(tmp / "out" / ids[0])


def test_outputs_agree_with_each_other_and_the_truth_is_kept(run):
    _, data, _, outs = run
    doc = json.loads(outs.coverage_json.read_text())
    v, f, obs_v = read_coverage_ply(outs.coverage_ply)
    v2, f2, obs_f = read_coverage_obj(outs.coverage_obj)
    g = doc["grid"]
    assert len(v) == g["rows"] * g["cols"] and np.allclose(v, v2, atol=1e-4) and (f == f2).all()
    observed = recorded_grid(doc).observed.reshape(-1)
    assert (obs_v == observed).all()
    assert (obs_f == (obs_v[f].sum(axis=1) >= 2)).all()
    area = np.asarray(g["area_mm2"]).reshape(-1)
    assert doc["fraction"] == pytest.approx(area[observed].sum() / area.sum(), abs=1e-6)
    assert 0.0 < doc["fraction"] < 1.0
    labels = np.asarray(g["hole"]).reshape(-1)
    assert not (labels[observed] > 0).any()  # a hole is never a seen cell
    for h in doc["holes"]:
        assert h["area_mm2"] == pytest.approx(area[labels == h["id"]].sum(), abs=1e-2)
    # ingest kept the dataset's coverage mesh, byte for byte
    src = data / outs.root.name / "coverage_mesh.obj"
    assert outs.coverage_gt.read_bytes() == src.read_bytes()


def test_metrics_summary_and_report_carry_the_coverage(run):
    tmp, data, _, outs = run
    cov = json.loads(outs.metrics.read_text())["coverage"]
    assert cov["available"] and cov["fraction"] == json.loads(
        outs.coverage_json.read_text())["fraction"]
    for key in ("vs_clear_lens", "vs_dataset"):
        v = cov[key]
        assert v["available"] and 0.0 <= v["fraction_true"] <= 1.0
        assert v["fraction_error"] == pytest.approx(cov["fraction"] - v["fraction_true"],
                                                    abs=1e-5)
        assert 0.0 <= v["blind_iou"] <= 1.0
    # the clear-lens truth leaves the flush frames and the pixels behind drops and debris out:
    # it never sees more than the dataset's
    assert cov["vs_clear_lens"]["fraction_true"] <= cov["vs_dataset"]["fraction_true"] + 1e-9
    rows = list(csv.DictReader((tmp / "out" / "summary.csv").open()))
    assert float(rows[0]["coverage"]) == pytest.approx(cov["fraction"], abs=1e-6)
    res = subprocess.run([sys.executable, "-m", "endomd_batch", "report", str(tmp / "out")],
                         capture_output=True, text=True, env=ENV, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    page = (tmp / "out" / "report" / outs.root.name / "index.html").read_text()
    assert "<h2>Coverage</h2>" in page and f"{cov['fraction']:.1%}" in page
    assert (tmp / "out" / "report" / outs.root.name / "coverage_map.png").is_file()
    assert "blind spots (coverage)" in page  # the 3D view's layer


def test_a_damaged_output_redoes_the_stage_to_the_same_bytes(run):
    _, _, manifest, outs = run
    before = {p: p.read_bytes() for p in (outs.coverage_json, outs.coverage_ply,
                                          outs.coverage_obj, outs.coverage_map)}
    outs.coverage_ply.write_bytes(b"damaged")
    res = _process(manifest, "--workers", "1")
    assert res.returncode == 0, res.stderr[-2000:]
    db = sqlite3.connect(outs.root.parent / "ledger.sqlite")
    jobs = {stage: (outcome, repair) for stage, outcome, repair in
            db.execute("SELECT stage, outcome, repair FROM jobs")}
    db.close()
    assert jobs["coverage"][0] == "ran" and "coverage.ply" in jobs["coverage"][1], jobs
    assert jobs["slam"][0] == jobs["export"][0] == "unchanged", jobs
    for p, b in before.items():
        assert p.read_bytes() == b, p.name


def test_disabling_the_stage_removes_the_earlier_outputs(run, tmp_path):
    tmp, _, manifest, outs = run
    m = yaml.safe_load(manifest.read_text())
    cfg = yaml.safe_load((tmp / "tiny.yaml").read_text())
    cfg["coverage"] = {"enabled": False}
    (tmp / "tiny_off.yaml").write_text(yaml.safe_dump(cfg))
    m["config"] = str(tmp / "tiny_off.yaml")
    off = tmp / "manifest_off.yaml"
    off.write_text(yaml.safe_dump(m))
    res = _process(off)
    assert res.returncode == 0, res.stderr[-2000:]
    assert not outs.coverage_json.exists() and not outs.coverage_ply.exists()
    cov = json.loads(outs.metrics.read_text())["coverage"]
    assert cov == {"available": False,
                   "reason": "no coverage.json (coverage stage not run, disabled or failed)"}
    res = _process(manifest)  # and back on: the same outputs as the first run
    assert res.returncode == 0 and outs.coverage_json.is_file(), res.stderr[-2000:]


def test_export_command_rebuilds_the_coverage_from_the_new_mesh(run):
    _, _, _, outs = run
    mesh_before = outs.mesh.read_bytes()
    tube_before = read_coverage_ply(outs.coverage_ply)[0]
    res = subprocess.run([sys.executable, "-m", "endomd_batch", "export", str(outs.root),
                          "--set", "export.voxel_mm=1.5", "--set", "export.trunc_mm=6"],
                         capture_output=True, text=True, env=ENV, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "coverage" in res.stderr and outs.mesh.read_bytes() != mesh_before
    # the tube's radii now come from the coarser mesh
    tube = read_coverage_ply(outs.coverage_ply)[0]
    assert tube.shape == tube_before.shape and not np.allclose(tube, tube_before, atol=1e-4)


def test_frames_with_a_closed_gate_observe_nothing(run, tmp_path):
    """The same run with every frame's gate closed in frames.csv (a recording that is one long
    flush) sees no wall at all; with the flush frames' gate closed, as the run had it, it sees
    what it saw."""
    from endomd_batch.coverage.compute import compute_coverage
    from endomd_batch.coverage.settings import CoverageSettings

    _, _, _, outs = run
    copy = tmp_path / outs.root.name
    shutil.copytree(outs.root, copy, ignore=shutil.ignore_patterns("checkpoints", "online"))
    same = compute_coverage(copy, copy / "frames.h5", CoverageSettings())
    assert same.fraction == json.loads(outs.coverage_json.read_text())["fraction"] > 0
    rows = list(csv.DictReader((copy / "frames.csv").open()))
    with (copy / "frames.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows({**r, "gate": "0"} for r in rows)
    blind = compute_coverage(copy, copy / "frames.h5", CoverageSettings())
    doc = json.loads((copy / "coverage.json").read_text())
    assert blind.fraction == 0.0 and doc["frames_used"] == 0 and doc["n_holes"] == 1
