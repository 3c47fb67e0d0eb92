"""Reliability of `process` (slow: real worker processes, real SLAM runs on tiny sequences).

- a missing and a corrupt sequence fail alone, with their reasons in the ledger and `status`;
- workers SIGKILLed at random points and inside named windows (checkpoint write, mesh export,
  ledger commit): rerunning until done gives the reference's outputs, no partial files, every
  job ran once;
- a disk that fills up during a checkpoint (tmpfs; skipped where mount is not permitted): one
  error line, the previous checkpoint intact, a resume after freeing space gives the outputs;
- two `process` commands at once never run a job twice;
- an unwritable output root and a full disk give one-line errors.
"""

from __future__ import annotations

import os
import random
import resource
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cohortfactory import assert_same_outputs, make_dataset, write_cohort
from faultkit import FaultyCommand, check_cohort, disk_full_during_checkpoint

from endomd_batch.job.spec import STAGES

pytestmark = pytest.mark.slow

ENV = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", COLUMNS="200")
GOOD = ["tiny_000", "tiny_001", "tiny_002"]


def _process_cmd(manifest: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "endomd_batch", "process", str(manifest), "--workers", "2",
            *args]


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300, **kw)


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:")]


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """Three good tiny sequences, a corrupt one and a missing one; one uninterrupted run."""
    tmp = tmp_path_factory.mktemp("cohort")
    data = tmp / "data"
    make_dataset(data, 3, frames=16)
    shutil.copytree(data / "tiny_000", data / "corrupt")
    (data / "corrupt" / "rgb" / "0003.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    manifest = write_cohort(tmp, data, GOOD + ["missing", "corrupt"], out="ref")
    return tmp, data, _run(_process_cmd(manifest))


def _ledger_rows(root: Path) -> list[sqlite3.Row]:
    db = sqlite3.connect(root / "ledger.sqlite")
    db.row_factory = sqlite3.Row
    try:
        return db.execute("SELECT * FROM jobs").fetchall()
    finally:
        db.close()


def test_bad_sequences_fail_alone_with_their_reasons(cohort):
    tmp, _data, res = cohort
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    errors = _error_lines(res.stderr)
    assert len(errors) == 2, errors
    missing = next(e for e in errors if "missing" in e)
    corrupt = next(e for e in errors if "corrupt" in e)
    assert "not found" in missing
    assert "0003.png" in corrupt
    rows = _ledger_rows(tmp / "ref")
    for r in rows:
        if r["seq_id"] in GOOD:
            assert r["state"] == "done", dict(r)
    bad = {(r["seq_id"], r["stage"]): r for r in rows if r["seq_id"] not in GOOD}
    assert bad["missing", "ingest"]["state"] == "failed"
    assert bad["missing", "ingest"]["attempts"] == 3  # retried twice, then failed
    assert bad["corrupt", "ingest"]["state"] == "failed"
    assert bad["corrupt", "slam"]["error"] == "not run: ingest failed"
    status = _run([sys.executable, "-m", "endomd_batch", "status", str(tmp / "ref")])
    assert status.returncode == 0 and "Traceback" not in status.stderr
    line = next(ln for ln in status.stdout.splitlines() if ln.startswith("corrupt/ingest"))
    assert "failed" in line and "0003.png" in line
    assert any(ln.startswith("missing/ingest") and "not found" in ln
               for ln in status.stdout.splitlines())


def test_killed_workers_resume_to_the_uninterrupted_outputs(cohort):
    """SIGKILLs at random moments of a job, of the whole command, and inside the named windows
    (a checkpoint and the mesh written but not renamed, a ledger transaction not committed);
    scripts/benchmark_faults.py does the same with >= 20 kills."""
    tmp, data, _ = cohort
    manifest = write_cohort(tmp, data, GOOD, out="faulty")
    root = tmp / "faulty"
    rng = random.Random(20240607)
    faulty = FaultyCommand(tmp, manifest, rng)
    # the kills that need a job running come while most of the cohort's work is still ahead
    # (with the fused kernel the three tiny sequences are done within a few kills)
    plan = ["random", "command", "checkpoint write", "random", "mesh export", "ledger commit"]
    kills, missed = [], []
    for kind in plan:
        hit = next((h for _ in range(3) if (h := faulty.kill(kind)) is not None), None)
        (kills if hit else missed).append(hit or kind)
    faulty.finish()
    for _ in range(3):  # no faults now: rerun until done
        res = _run(_process_cmd(manifest))
        if res.returncode == 0:
            break
    assert res.returncode == 0, res.stderr[-2000:]
    print(f"{faulty.commands + 1} commands, kills: {kills}")
    assert not missed, (missed, kills)
    # a named window was hit while its temporary file existed
    assert all("temp not seen" not in k for k in kills), kills
    time.sleep(0.5)  # workers of a killed command notice within a heartbeat and exit
    chk = check_cohort(root)
    assert chk.states == {"done"} and chk.n_jobs == 3 * len(STAGES), chk
    assert not chk.leftovers, chk.leftovers  # no temporary left behind
    # every job's work was done exactly once: one `ran`, or found complete after a kill
    assert chk.n_ran + len(chk.found_done) == 3 * len(STAGES) and not chk.ran_more_than_once, chk
    for seq in GOOD:
        assert_same_outputs(tmp / "ref" / seq, root / seq)


def test_a_disk_filling_up_during_a_checkpoint_keeps_the_previous_one(cohort):
    tmp, data, _ = cohort
    manifest = write_cohort(tmp, data, GOOD[:1], out="tmpfs/out")
    r = disk_full_during_checkpoint(tmp, manifest, tmp / "tmpfs", GOOD[0],
                                    lambda root: assert_same_outputs(tmp / "ref" / GOOD[0],
                                                                     root / GOOD[0]))
    if r.skipped:
        pytest.skip(r.skipped)
    assert r.rc_full == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert len(r.error_lines) == 1, r.stderr[-2000:]
    assert "disk full" in r.error_lines[0] and "tmpfs/out/tiny_000" in r.error_lines[0]
    # the checkpoint before still loads, the one being written left nothing
    assert r.previous_loads and r.checkpoints_after == r.checkpoints_before == ["000003.pt"]
    assert not r.leftovers, r.leftovers
    # once space is freed, the rerun resumes from it to the uninterrupted outputs
    assert r.rc_resume == 0, r.stderr[-2000:]
    assert "resumed after frame 3" in r.slam_note and r.compared > 10, r


def test_two_commands_at_once_never_run_a_job_twice(cohort):
    tmp, data, _ = cohort
    manifest = write_cohort(tmp, data, GOOD, out="twice")
    cmd = [sys.executable, "-m", "endomd_batch", "process", str(manifest), "--workers", "1"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ENV) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-1500:] for o in outs]
    db = sqlite3.connect(tmp / "twice" / "ledger.sqlite")
    ran = db.execute("SELECT seq_id, stage, COUNT(*) FROM events WHERE event='ran'"
                     " GROUP BY seq_id, stage").fetchall()
    workers = {w for (w,) in db.execute("SELECT DISTINCT worker FROM jobs")}
    db.close()
    assert len(ran) == 3 * len(STAGES) and all(n == 1 for *_, n in ran), ran
    assert len({w.rsplit("-", 1)[1] for w in workers}) == 2  # both commands did work


def test_unwritable_output_root_is_one_line(cohort, tmp_path):
    _, data, _ = cohort
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    manifest = write_cohort(tmp_path, data, GOOD[:1], out="not_a_folder/out")
    res = _run([sys.executable, "-m", "endomd_batch", "process", str(manifest)])
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    errors = _error_lines(res.stderr)
    assert len(errors) == 1 and "not_a_folder" in errors[0], res.stderr


def test_full_disk_is_one_line_per_failure_not_a_traceback(cohort, tmp_path):
    _, data, _ = cohort
    manifest = write_cohort(tmp_path, data, GOOD[:1], out="full")

    def small_disk():  # files may not grow past 150 kB: writes then fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000))

    res = _run(_process_cmd(manifest, "--retries", "0"), preexec_fn=small_disk)
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    errors = _error_lines(res.stderr)
    assert len(errors) == 1, res.stderr[-2000:]
    assert "disk full" in errors[0] and "full/tiny_000" in errors[0], errors
