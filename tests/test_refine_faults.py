"""The hindsight pass in a cohort run: a failing pass keeps the online outputs exported and says
so; a SIGKILL inside it resumes to the uninterrupted outputs; with it off the exports are the
online pass's, bit for bit (slow: `process` runs in subprocesses)."""

from __future__ import annotations

import filecmp
import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from cohortfactory import assert_same_outputs, make_dataset, write_cohort
from faultkit import fault_env

pytestmark = pytest.mark.slow
SEQ = "tiny_000"
FAST = {"refine.checkpoint_every_frames": 4}


def _process(manifest: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "endomd_batch", "process", str(manifest),
                           "--workers", "1", "--retries", "0"], capture_output=True, text=True,
                          env=env, timeout=300)


def _job(root: Path, stage: str) -> dict:
    db = sqlite3.connect(root / "ledger.sqlite")
    db.row_factory = sqlite3.Row
    try:
        return dict(db.execute("SELECT * FROM jobs WHERE seq_id=? AND stage=?",
                               (SEQ, stage)).fetchone())
    finally:
        db.close()


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("refine_faults")
    make_dataset(tmp / "data", 1, frames=12)
    ref = write_cohort(tmp, tmp / "data", [SEQ], out="ref", extra={"overrides": FAST})
    res = _process(ref, fault_env(None, tmp / "flags"))
    assert res.returncode == 0, res.stderr[-2000:]
    return tmp


def test_a_failing_refine_keeps_the_online_outputs_exported(cohort, tmp_path):
    manifest = write_cohort(tmp_path, cohort / "data", [SEQ], out="out",
                            extra={"overrides": FAST})
    res = _process(manifest, fault_env("refine.step@3=fail", tmp_path / "flags"))
    assert res.returncode == 0, res.stderr[-2000:]
    seq = tmp_path / "out" / SEQ
    refine = _job(tmp_path / "out", "refine")
    assert refine["outcome"] == "fallback" and "injected fault" in refine["note"]
    run = json.loads((seq / "refine_run.json").read_text())
    assert run["status"] == "failed" and "injected fault" in run["reason"]
    # the online outputs stand under the usual names; the later stages ran on them
    for name in ("trajectory.txt", "static_gaussians.ply", "frames.csv"):
        assert filecmp.cmp(seq / "online" / name, seq / name, shallow=False), name
    for p in sorted((seq / "online" / "transient").glob("*.exr")):
        assert filecmp.cmp(p, seq / "transient" / p.name, shallow=False)
    assert _job(tmp_path / "out", "export")["state"] == "done" and (seq / "mesh.ply").is_file()
    assert json.loads((seq / "metrics.json").read_text())["sequence"] == SEQ
    assert "refine failed" in res.stderr  # the summary says so
    # the report says the pass failed and the online outputs were exported
    # (on a copy: the report adds plots to the sequence folder)
    shutil.copytree(tmp_path / "out", tmp_path / "copy")
    rep = subprocess.run([sys.executable, "-m", "endomd_batch", "report", str(tmp_path / "copy")],
                         capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stderr
    page = (tmp_path / "copy" / "report" / SEQ / "index.html").read_text()
    assert "The hindsight pass failed" in page and "injected fault" in page
    index = (tmp_path / "copy" / "report" / "index.html").read_text()
    assert "failed: online exported" in index  # the cohort table's hindsight column
    # the next run retries the pass (its failure was not recorded as done for these inputs)
    res = _process(manifest, fault_env(None, tmp_path / "flags"))
    assert res.returncode == 0, res.stderr[-2000:]
    assert _job(tmp_path / "out", "refine")["outcome"] == "ran"
    assert_same_outputs(cohort / "ref" / SEQ, seq)


def test_a_sigkill_during_refine_resumes_to_the_uninterrupted_outputs(cohort, tmp_path):
    manifest = write_cohort(tmp_path, cohort / "data", [SEQ], out="out",
                            extra={"overrides": FAST})
    res = _process(manifest, fault_env("refine.step@7=kill", tmp_path / "flags"))
    assert res.returncode != 0
    seq = tmp_path / "out" / SEQ
    assert list((seq / "refine_work" / "checkpoints").glob("*.pt"))  # one at step 4
    res = _process(manifest, fault_env(None, tmp_path / "flags"))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resumed at step 4" in _job(tmp_path / "out", "refine")["note"]
    assert_same_outputs(cohort / "ref" / SEQ, seq)


def test_with_refine_off_the_exports_are_the_online_pass_bit_for_bit(cohort, tmp_path):
    manifest = write_cohort(tmp_path, cohort / "data", [SEQ], out="off",
                            extra={"overrides": {**FAST, "refine.enabled": False}})
    res = _process(manifest, fault_env(None, tmp_path / "flags"))
    assert res.returncode == 0, res.stderr[-2000:]
    off, on = tmp_path / "off" / SEQ, cohort / "ref" / SEQ / "online"
    assert not (off / "online").exists() and not (off / "refine_run.json").exists()
    for name in ("trajectory.txt", "static_gaussians.ply", "mesh.ply"):
        assert filecmp.cmp(on / name, off / name, shallow=False), name
    exrs = sorted(p.name for p in (on / "transient").glob("*.exr"))
    assert exrs and exrs == sorted(p.name for p in (off / "transient").glob("*.exr"))
    assert all(filecmp.cmp(on / "transient" / n, off / "transient" / n, shallow=False)
               for n in exrs)
