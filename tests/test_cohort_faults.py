"""Reliability of `process` (slow: real worker processes, real SLAM runs on tiny sequences).

- a missing and a corrupt sequence fail alone, with their reasons in the ledger and `status`;
- workers SIGKILLed at random points: rerunning until done gives the reference's outputs, no
  partial files, every job done;
- two `process` commands at once never run a job twice;
- an unwritable output root and a full disk give one-line errors.
"""

from __future__ import annotations

import os
import random
import resource
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cohortfactory import assert_same_outputs, make_dataset, write_cohort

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
    make_dataset(data, 3, frames=10)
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


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def _running_jobs(root: Path) -> list[tuple[str, str, int]]:
    try:
        db = sqlite3.connect(f"file:{root / 'ledger.sqlite'}?mode=ro", uri=True, timeout=5)
        try:
            return db.execute("SELECT seq_id, stage, pid FROM jobs WHERE state='running'").fetchall()
        finally:
            db.close()
    except sqlite3.Error:
        return []


def _held_by(root: Path, pids: list[int]) -> list[tuple[str, str, int]]:
    return [j for j in _running_jobs(root) if j[2] in pids]


def test_killed_workers_resume_to_the_uninterrupted_outputs(cohort):
    tmp, data, _ = cohort
    manifest = write_cohort(tmp, data, GOOD, out="faulty")
    root = tmp / "faulty"
    rng = random.Random(20240607)
    kills: list[str] = []
    runs = 0
    while True:
        runs += 1
        assert runs <= 20, f"not done after {runs - 1} runs; kills: {kills}"
        log = open(tmp / f"faulty_run{runs}.log", "w")
        p = subprocess.Popen(_process_cmd(manifest), stdout=log, stderr=log, env=ENV,
                             start_new_session=True)
        # kill points spread over the run: once a worker holds a job, a random moment later
        # the worker holding one (its stage is whatever runs then), or the whole command
        while len(kills) < 6 and p.poll() is None:
            deadline = time.monotonic() + 30
            while (p.poll() is None and time.monotonic() < deadline
                   and not _held_by(root, _children(p.pid))):
                time.sleep(0.05)
            time.sleep(rng.uniform(0.0, 1.5))
            if p.poll() is not None:
                break
            if len(kills) == 2:
                os.killpg(p.pid, signal.SIGKILL)  # the command itself, workers and all
                kills.append("command")
                break
            running = _held_by(root, _children(p.pid))
            if running:
                seq, stage, pid = rng.choice(running)
                os.kill(pid, signal.SIGKILL)
                kills.append(f"{seq}/{stage}")
            elif (kids := _children(p.pid)):
                os.kill(rng.choice(kids), signal.SIGKILL)
                kills.append("idle worker")
        rc = p.wait(timeout=300)
        log.close()
        if len(kills) >= 5 and rc == 0:
            break
    print(f"{runs} runs, kills: {kills}")  # the loop only ends with >= 5 kills and rc 0
    assert sum("/" in k for k in kills) >= 4, kills  # most kills hit a worker holding a job
    time.sleep(0.5)  # workers of a killed command notice within a heartbeat and exit
    rows = _ledger_rows(root)
    assert {r["state"] for r in rows} == {"done"} and len(rows) == 15
    # no temporary left behind under the final names' folders, and nothing half-written
    leftovers = [p for p in root.rglob("*") if ".part" in p.name]
    assert not leftovers, leftovers
    for seq in GOOD:
        assert_same_outputs(tmp / "ref" / seq, root / seq)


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
    assert len(ran) == 15 and all(n == 1 for *_, n in ran), ran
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
