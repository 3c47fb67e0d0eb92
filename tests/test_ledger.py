"""The SQLite job ledger: readiness, transactional claims, dead-worker requeue, retries."""

import json
import subprocess
import sys
import time

import pytest

from endomd_batch.batch.ledger import Ledger, WorkerId
from endomd_batch.errors import EndoMDError

STAGES = ("ingest", "match", "slam")


def _jobs(seqs, stages=STAGES):
    return [(s, st, i, j, {"seq": s, "stage": st})
            for i, s in enumerate(seqs) for j, st in enumerate(stages)]


def _worker(name="w", pid=None, host=None):
    w = WorkerId.this_process(name, "cpu")
    return WorkerId(name, "cpu", pid or w.pid, host or w.host)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()  # reaped: the pid names no process now
    return p.pid


def test_a_stage_is_ready_only_after_the_earlier_stages_finished(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.enqueue("r", _jobs(["a", "b"]), max_attempts=1)
        w1, w2 = _worker("w1"), _worker("w2")
        c1 = led.claim(w1, ["a", "b"])
        c2 = led.claim(w2, ["a", "b"])
        assert (c1.seq_id, c1.stage) == ("a", "ingest")
        assert (c2.seq_id, c2.stage) == ("b", "ingest")  # a/match waits on a/ingest
        assert led.claim(w1, ["a", "b"]) is None
        led.finish(c1, w1, "done", "ran", 1.0, "ih", "ch")
        c3 = led.claim(w1, ["a", "b"], prefer="a")
        assert (c3.seq_id, c3.stage, c3.spec) == ("a", "match", {"seq": "a", "stage": "match"})
        # a claim only sees the sequences it is given
        assert led.claim(w2, ["zzz"]) is None


def test_concurrent_processes_never_claim_the_same_job(tmp_path):
    path = tmp_path / "l.sqlite"
    seqs = [f"s{i:02d}" for i in range(30)]
    with Ledger(path) as led:
        led.enqueue("r", _jobs(seqs, ("ingest",)), max_attempts=1)
    go = tmp_path / "go"
    script = (
        "import json, sys, time\n"
        "from pathlib import Path\n"
        "from endomd_batch.batch.ledger import Ledger, WorkerId\n"
        f"led = Ledger({str(path)!r}); w = WorkerId.this_process(sys.argv[1], 'cpu')\n"
        f"seqs = {seqs!r}; got = []\n"
        "print('ready', flush=True)\n"
        f"while not Path({str(go)!r}).exists(): time.sleep(0.005)\n"
        "while (c := led.claim(w, seqs)) is not None:\n"
        "    time.sleep(0.01)  # the job's work: the others claim meanwhile\n"
        "    got.append(c.seq_id); led.finish(c, w, 'done', 'ran', 0.0, 'i', 'c')\n"
        "print(json.dumps(got))\n")
    procs = [subprocess.Popen([sys.executable, "-c", script, f"w{k}"], stdout=subprocess.PIPE,
                              text=True) for k in range(4)]
    for p in procs:  # all started and connected: then let them race
        assert p.stdout.readline().strip() == "ready"
    go.touch()
    claimed = [json.loads(p.communicate(timeout=60)[0]) for p in procs]
    flat = [s for got in claimed for s in got]
    assert sorted(flat) == seqs  # every job exactly once
    assert sum(1 for got in claimed if got) >= 3  # they really raced


def test_a_job_held_by_a_dead_worker_goes_back_to_pending(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.enqueue("r", _jobs(["a"]), max_attempts=2)
        dead = _worker("dead", pid=_dead_pid())
        c = led.claim(dead, ["a"])
        assert c.attempt == 1
        alive = _worker("alive")
        again = led.claim(alive, ["a"])  # the claim requeues the dead worker's job first
        assert (again.seq_id, again.stage, again.attempt) == ("a", "ingest", 2)
        row = next(r for r in led.jobs() if r.stage == "ingest")
        assert row.state == "running" and row.worker == "alive"
        assert [e["event"] for e in led.events("retry")] == ["retry"]


def test_a_worker_that_dies_on_its_last_attempt_fails_the_job_and_its_later_stages(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.enqueue("r", _jobs(["a"]), max_attempts=1)
        led.claim(_worker("dead", pid=_dead_pid()), ["a"])
        assert led.requeue_dead() == 1
        rows = {r.stage: r for r in led.jobs()}
        assert rows["ingest"].state == "failed" and "died while running it" in rows["ingest"].error
        assert rows["match"].state == "failed" and rows["match"].error == "not run: ingest failed"
        assert not led.has_open_jobs(["a"])


def test_a_stale_heartbeat_from_another_host_requeues(tmp_path):
    with Ledger(tmp_path / "l.sqlite", stale_after_s=0.3) as led:
        led.enqueue("r", _jobs(["a"], ("ingest",)), max_attempts=3)
        far = _worker("far", pid=1, host="some-other-host")
        led.claim(far, ["a"])
        assert led.claim(_worker("here"), ["a"]) is None  # fresh heartbeat: still held
        time.sleep(0.4)
        c = led.claim(_worker("here"), ["a"])
        assert c is not None and c.attempt == 2


def test_failures_retry_then_fail_with_the_reason(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.enqueue("r", _jobs(["a"]), max_attempts=2)
        w = _worker()
        c = led.claim(w, ["a"])
        assert led.fail(c, w, "frame 3: corrupt\nsecond line", 0.1) == "pending"
        c = led.claim(w, ["a"])
        assert c.attempt == 2
        assert led.fail(c, w, "frame 3: corrupt", 0.1) == "failed"
        rows = {r.stage: r for r in led.jobs()}
        assert rows["ingest"].error == "frame 3: corrupt" and rows["ingest"].attempts == 2
        assert rows["slam"].state == "failed"
        # the next run retries it from scratch
        led.enqueue("r2", _jobs(["a"]), max_attempts=2)
        assert {r.state for r in led.jobs()} == {"pending"}
        assert all(r.attempts == 0 for r in led.jobs())


def test_success_records_hashes_and_a_new_run_rechecks_them(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.enqueue("r1", _jobs(["a"], ("ingest",)), max_attempts=1)
        w = _worker()
        c = led.claim(w, ["a"])
        led.finish(c, w, "done", "ran", 2.5, "in1", "cf1", n_frames=12)
        led.finish_run("r1")
        led.enqueue("r2", _jobs(["a"], ("ingest",)), max_attempts=1)
        c = led.claim(w, ["a"])
        assert (c.input_hash, c.config_hash) == ("in1", "cf1")
        led.finish(c, w, "done", "unchanged", 0.0, "in1", "cf1")
        led.enqueue("r3", _jobs(["a"], ("ingest",)), max_attempts=1, force=True)
        assert led.claim(w, ["a"]).input_hash is None  # --force forgets them


def test_a_second_command_joins_a_live_run_without_resetting_its_work(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as a, Ledger(tmp_path / "l.sqlite") as b:
        a.start_run("A", "local")
        a.enqueue("A", _jobs(["s"]), max_attempts=1)
        w = _worker()
        c = a.claim(w, ["s"])
        a.finish(c, w, "done", "ran", 1.0, "i", "c")
        assert b.enqueue("B", _jobs(["s"]), max_attempts=1) is True  # joined A
        states = {r.stage: r.state for r in b.jobs()}
        assert states == {"ingest": "done", "match": "pending", "slam": "pending"}


def test_an_unusable_ledger_location_is_a_one_line_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(EndoMDError) as exc:
        Ledger(blocker / "out" / "ledger.sqlite")
    assert "\n" not in str(exc.value) and "file" in str(exc.value)


def test_the_reports_look_at_the_ledger_takes_no_write_lock(tmp_path):
    """The report reads the ledger while a `process` holds its write lock: a read-only
    connection reads the last committed state instead of waiting for the lock (a writer's
    open takes BEGIN IMMEDIATE and would wait its 60 s timeout, then fail)."""
    import sqlite3
    import threading

    from endomd_batch.outputs_contract import LEDGER_NAME
    from endomd_batch.report.failures import ledger_states

    with Ledger(tmp_path / LEDGER_NAME) as led:
        led.enqueue("r", _jobs(["a"]), max_attempts=1)
        w = _worker()
        led.fail(led.claim(w, ["a"]), w, "frame 3: corrupt", 0.1)
    holder = sqlite3.connect(tmp_path / LEDGER_NAME, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # another command's write in progress
    holder.execute("UPDATE jobs SET note='uncommitted' WHERE stage='slam'")
    got: dict = {}
    t = threading.Thread(target=lambda: got.update(res=ledger_states(tmp_path)))
    t.start()
    t.join(timeout=30)
    try:
        assert not t.is_alive(), "the report waited for the write lock"
        states, problem = got["res"]
        assert problem is None and states["a"].failed and "corrupt" in states["a"].message
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    with Ledger(tmp_path / LEDGER_NAME, read_only=True) as ro:
        assert {r.stage for r in ro.jobs()} == set(STAGES)
        with pytest.raises(EndoMDError, match="read-only"):
            ro.requeue_dead()


def test_status_fits_80_columns_with_a_row_per_sequence(tmp_path):
    """`status` at 80 columns: every sequence and its stages on one line, names in full (its
    ten-column per-job table cut them to four letters); `--jobs` keeps the per-job table."""
    import os

    from endomd_batch.job.spec import STAGES as ALL_STAGES
    from endomd_batch.outputs_contract import LEDGER_NAME

    seqs = ["cecum_t1_a_under_review", "sigmoid_t3_b"]
    with Ledger(tmp_path / LEDGER_NAME) as led:
        led.enqueue("r", _jobs(seqs, ALL_STAGES), max_attempts=1)
        w = _worker()
        c = led.claim(w, [seqs[1]])
        led.fail(c, w, "frame 3: corrupt", 0.1)
    env = dict(os.environ, COLUMNS="80")
    res = subprocess.run([sys.executable, "-m", "endomd_batch", "status", str(tmp_path)],
                         capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    table = [ln for ln in lines if ln[:1] == " " and ln.strip().startswith(tuple(seqs))]
    assert len(table) == 2 and all(len(ln) <= 80 for ln in table), table
    assert table[0].split()[0] == seqs[0]  # the name in full
    assert "pending" in table[0] and table[0].count("·") == len(ALL_STAGES)
    assert "failed" in table[1] and table[1].count("✗") == len(ALL_STAGES)
    assert any(ln.startswith(f"{seqs[1]}/ingest (failed): frame 3: corrupt") for ln in lines)
    detail = subprocess.run([sys.executable, "-m", "endomd_batch", "status", str(tmp_path),
                             "--jobs"], capture_output=True, text=True,
                            env=dict(env, COLUMNS="250"), timeout=120)
    assert detail.returncode == 0 and detail.stdout.count(seqs[0]) == len(ALL_STAGES)
