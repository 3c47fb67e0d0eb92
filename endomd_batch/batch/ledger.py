"""The SQLite job ledger at `<output_root>/ledger.sqlite`: one row per (sequence, stage).

It is the queue and the record at once: workers claim the next ready job in a write transaction
(`BEGIN IMMEDIATE`, so two workers or two `process` commands never take the same one), heartbeat
while they run it and write its outcome; a job left `running` by a dead worker (pid gone on this
host, or heartbeat stale) goes back to pending. `events` is the append-only history (every claim,
run, skip, failure and requeue) that `status` and the tests read. `outputs` holds what each
finished job wrote (path relative to the sequence folder, size, sha256): a rerun and
`status --verify` check the files against it.

Schema 3 added `outputs` and `jobs.repair`, schema 4 each record's stat (mtime, inode); an
older ledger is migrated when opened (schema-2 jobs have no output records yet, schema-3
records no stat: their next rerun hashes and records them).

The file must live on a local disk of the host that writes it: SQLite's locking is not safe over
network file systems, which is why the Ray executor writes it from the driver only.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sqlite3
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from endomd_batch.batch.ledger_reader import LedgerReader
from endomd_batch.batch.ledger_rows import (
    DONE,
    FAILED,
    FINISHED,
    PENDING,
    RUNNING,
    SCHEMA_SQL,
    SCHEMA_VERSION,
    SKIPPED,
    Claim,
    JobRow,
    WorkerId,
    pid_alive,
)
from endomd_batch.errors import EndoMDError, one_line
from endomd_batch.faults import fault_point
from endomd_batch.job.records import OutputRecord
from endomd_batch.outputs_contract import LEDGER_NAME

__all__ = ["DONE", "FAILED", "FINISHED", "LEDGER_NAME", "PENDING", "RUNNING", "SCHEMA_VERSION",
           "SKIPPED", "Claim", "JobRow", "Ledger", "WorkerId", "open_existing", "pid_alive"]


class Ledger(LedgerReader):
    """One connection to the ledger; open one per process (SQLite connections are not shared).
    Its reads are `LedgerReader`'s."""

    def __init__(self, path: Path, stale_after_s: float = 120.0, read_only: bool = False):
        self.path = Path(path)
        self.stale_after_s = stale_after_s
        self.read_only = read_only
        if read_only:
            self._open_read_only()
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # isolation_level=None: we issue BEGIN IMMEDIATE ourselves, so a claim's read and
            # write happen under one write lock
            self.db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None)
            self.db.row_factory = sqlite3.Row
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            # checkpoint the WAL every 16 pages (default 1000: 4 MB): every heartbeat rewrites
            # its job's row with the spec JSON, so the WAL would grow by pages a second; small,
            # it leaves the disk's last space to the outputs and the ledger's own failure record
            self.db.execute("PRAGMA wal_autocheckpoint=16")
            with self._write():
                for stmt in SCHEMA_SQL.split(";"):
                    if stmt.strip():
                        self.db.execute(stmt)
                self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)",
                                (str(SCHEMA_VERSION),))
                version = self.db.execute(
                    "SELECT value FROM meta WHERE key='schema_version'").fetchone()[0]
                if version in ("2", "3"):
                    version = self._migrate(version)
        except OSError as exc:
            raise EndoMDError(f"cannot create the ledger ({exc.strerror or exc})",
                              exc.filename or self.path) from None
        except sqlite3.DatabaseError as exc:
            raise EndoMDError(f"cannot open the ledger ({exc})", self.path) from None
        if version != str(SCHEMA_VERSION):
            raise EndoMDError(f"ledger schema {version} is not {SCHEMA_VERSION}", self.path)

    def _migrate(self, version: str) -> str:
        """Schema 2 or 3 → 4 inside the opening transaction. 3 added `outputs` (created above
        with the schema when missing) and `jobs.repair`: old finished jobs keep no output
        records until rerun. 4 added the stat of each recorded file (`outputs.mtime_ns`,
        `inode`): records without it are hashed on the next rerun, as before."""
        cols = {r[1] for r in self.db.execute("PRAGMA table_info(jobs)")}
        if "repair" not in cols:
            self.db.execute("ALTER TABLE jobs ADD COLUMN repair TEXT")
        out_cols = {r[1] for r in self.db.execute("PRAGMA table_info(outputs)")}
        for col in ("mtime_ns", "inode"):
            if col not in out_cols:
                self.db.execute(f"ALTER TABLE outputs ADD COLUMN {col} INTEGER")
        self.db.execute("UPDATE meta SET value=? WHERE key='schema_version'",
                        (str(SCHEMA_VERSION),))
        self._event(None, None, "migrated", None, f"schema {version} -> {SCHEMA_VERSION}")
        return str(SCHEMA_VERSION)

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; SQLite errors (disk full, read-only) become one-line errors."""
        if self.read_only:
            raise EndoMDError("the ledger was opened read-only: nothing may be written",
                              self.path)
        try:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                yield self.db
            except BaseException:
                self.db.execute("ROLLBACK")
                raise
            fault_point("ledger.commit")  # fault-injection tests: written, not yet committed
            self.db.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            raise EndoMDError(f"ledger write failed ({exc})", self.path) from None

    def _event(self, seq_id: str | None, stage: str | None, event: str, worker: str | None = None,
               detail: str | None = None) -> None:
        self.db.execute(
            "INSERT INTO events (at, seq_id, stage, event, worker, detail) VALUES (?,?,?,?,?,?)",
            (time.time(), seq_id, stage, event, worker, detail))

    # -- runs ---------------------------------------------------------------------------------
    def start_run(self, run_id: str, executor: str) -> None:
        now = time.time()
        with self._write() as db:
            db.execute("INSERT INTO runs VALUES (?,?,?,?,?,?,NULL)",
                       (run_id, socket.gethostname(), os.getpid(), executor, now, now))

    def heartbeat_run(self, run_id: str) -> None:
        with self._write() as db:
            db.execute("UPDATE runs SET heartbeat_at=? WHERE run_id=?", (time.time(), run_id))

    def finish_run(self, run_id: str) -> None:
        with self._write() as db:
            db.execute("UPDATE runs SET finished_at=? WHERE run_id=?", (time.time(), run_id))

    def _live_other_runs(self, run_id: str) -> int:
        now, host, n = time.time(), socket.gethostname(), 0
        for r in self.db.execute("SELECT * FROM runs WHERE finished_at IS NULL AND run_id != ?",
                                 (run_id,)):
            fresh = now - (r["heartbeat_at"] or 0) < self.stale_after_s
            if fresh and (r["host"] != host or pid_alive(r["pid"])):
                n += 1
        return n

    # -- planning -----------------------------------------------------------------------------
    def enqueue(self, run_id: str, jobs: Iterable[tuple[str, str, int, int, dict]],
                max_attempts: int, force: bool = False,
                failed_now: dict[str, str] | None = None) -> bool:
        """Add or refresh this run's jobs; returns whether another live run was joined.

        With no other live run every finished job goes back to pending: the worker that claims it
        re-checks its hashes and skips it when nothing changed. While another `process` runs on
        the same root its finished jobs are left alone (they are current), so neither command
        repeats the other's work. `failed_now`: sequences that failed while planning (bad
        overrides) → their jobs are failed with that reason at once.
        """
        failed_now = failed_now or {}
        with self._write() as db:
            self._requeue_stale(db)
            joined = self._live_other_runs(run_id) > 0
            for seq_id, stage, seq_order, stage_order, spec in jobs:
                row = db.execute("SELECT state FROM jobs WHERE seq_id=? AND stage=?",
                                 (seq_id, stage)).fetchone()
                spec_json = json.dumps(spec, sort_keys=True)
                err = failed_now.get(seq_id)
                if row is None:
                    db.execute(
                        "INSERT INTO jobs (seq_id, stage, seq_order, stage_order, state, attempts,"
                        " max_attempts, spec, error) VALUES (?,?,?,?,?,0,?,?,?)",
                        (seq_id, stage, seq_order, stage_order, FAILED if err else PENDING,
                         max_attempts, spec_json, err))
                    continue
                if row["state"] == RUNNING or (joined and row["state"] != PENDING):
                    continue
                db.execute(
                    "UPDATE jobs SET state=?, attempts=0, max_attempts=?, seq_order=?,"
                    " stage_order=?, spec=?, error=?, outcome=NULL WHERE seq_id=? AND stage=?",
                    (FAILED if err else PENDING, max_attempts, seq_order, stage_order, spec_json,
                     err, seq_id, stage))
                if force:
                    db.execute("UPDATE jobs SET input_hash=NULL, config_hash=NULL"
                               " WHERE seq_id=? AND stage=?", (seq_id, stage))
            self._event(None, None, "enqueue", run_id, "joined" if joined else None)
        return joined

    # -- claiming -----------------------------------------------------------------------------
    def _requeue_stale(self, db: sqlite3.Connection) -> int:
        """Running jobs whose worker is gone go back to pending (or fail, out of attempts)."""
        now, host, n = time.time(), socket.gethostname(), 0
        for r in db.execute("SELECT * FROM jobs WHERE state=?", (RUNNING,)).fetchall():
            stale = now - (r["heartbeat_at"] or 0) > self.stale_after_s
            dead = r["host"] == host and r["pid"] is not None and not pid_alive(r["pid"])
            if stale or dead:
                self._release(db, r["seq_id"], r["stage"], r["attempts"], r["max_attempts"],
                              f"worker {r['worker']} died while running it", r["worker"])
                n += 1
        return n

    def requeue_dead(self) -> int:
        with self._write() as db:
            return self._requeue_stale(db)

    def claim(self, worker: WorkerId, seq_ids: list[str],
              prefer: str | None = None) -> Claim | None:
        """Take the next ready job of these sequences (earlier stages finished), or None."""
        with self._write() as db:
            self._requeue_stale(db)
            row = db.execute(
                """SELECT j.* FROM jobs j
                   WHERE j.state = 'pending' AND j.seq_id IN (SELECT value FROM json_each(?))
                     AND NOT EXISTS (SELECT 1 FROM jobs p WHERE p.seq_id = j.seq_id
                                     AND p.stage_order < j.stage_order
                                     AND p.state NOT IN ('done', 'skipped'))
                   ORDER BY (j.seq_id = ?) DESC, j.seq_order, j.stage_order LIMIT 1""",
                (json.dumps(seq_ids), prefer)).fetchone()
            if row is None:
                return None
            now = time.time()
            db.execute(
                "UPDATE jobs SET state='running', attempts=attempts+1, worker=?, device=?, host=?,"
                " pid=?, claimed_at=?, heartbeat_at=?, finished_at=NULL, seconds=NULL"
                " WHERE seq_id=? AND stage=?",
                (worker.name, worker.device, worker.host, worker.pid, now, now, row["seq_id"],
                 row["stage"]))
            self._event(row["seq_id"], row["stage"], "claimed", worker.name,
                        f"attempt {row['attempts'] + 1}")
            outputs = self._outputs(db, row["seq_id"], row["stage"])
        return Claim(row["seq_id"], row["stage"], json.loads(row["spec"]), row["attempts"] + 1,
                     row["input_hash"], row["config_hash"], outputs)

    def heartbeat(self, worker: WorkerId) -> None:
        with self._write() as db:
            db.execute("UPDATE jobs SET heartbeat_at=? WHERE state='running' AND worker=?",
                       (time.time(), worker.name))

    # -- outcomes -----------------------------------------------------------------------------
    def finish(self, claim: Claim, worker: WorkerId, state: str, outcome: str, seconds: float,
               input_hash: str | None, config_hash: str | None, n_frames: int | None = None,
               note: str | None = None, outputs: Iterable[OutputRecord] | None = None,
               repair: str | None = None) -> None:
        """Record a success; `outputs` (what the job wrote) replace the job's earlier records,
        `repair` says why a finished job was redone (None: it was not)."""
        with self._write() as db:
            cur = db.execute(
                "UPDATE jobs SET state=?, outcome=?, finished_at=?, seconds=?, input_hash=?,"
                " config_hash=?, n_frames=COALESCE(?, n_frames), note=?, error=NULL, repair=?"
                " WHERE seq_id=? AND stage=? AND worker=?",
                (state, outcome, time.time(), seconds, input_hash, config_hash, n_frames, note,
                 repair, claim.seq_id, claim.stage, worker.name))
            if cur.rowcount and outputs is not None:
                db.execute("DELETE FROM outputs WHERE seq_id=? AND stage=?",
                           (claim.seq_id, claim.stage))
                db.executemany(
                    "INSERT OR REPLACE INTO outputs VALUES (?,?,?,?,?,?,?)",
                    [(claim.seq_id, claim.stage, o.path, o.size, o.sha256, o.mtime_ns, o.inode)
                     for o in outputs])
            self._event(claim.seq_id, claim.stage, outcome, worker.name,
                        f"{seconds:.3f}s" + (f"; {repair}" if repair else ""))

    def fail(self, claim: Claim, worker: WorkerId, error: str, seconds: float) -> str:
        """Record a failure: back to pending while attempts remain, else failed. Returns state."""
        with self._write() as db:
            row = db.execute("SELECT attempts, max_attempts, state, worker FROM jobs"
                             " WHERE seq_id=? AND stage=?", (claim.seq_id, claim.stage)).fetchone()
            if row["state"] != RUNNING or row["worker"] != worker.name:
                return row["state"]  # requeued as stale meanwhile: another worker owns it now
            state = self._release(db, claim.seq_id, claim.stage, row["attempts"],
                                  row["max_attempts"], error, worker.name)
            db.execute("UPDATE jobs SET seconds=? WHERE seq_id=? AND stage=?",
                       (seconds, claim.seq_id, claim.stage))
        return state

    def _release(self, db: sqlite3.Connection, seq_id: str, stage: str, attempts: int,
                 max_attempts: int, error: str, worker: str | None) -> str:
        error = one_line(error)
        state = PENDING if attempts < max_attempts else FAILED
        # the record of its last success stays: a retry whose inputs and files are still those
        # of that success is `unchanged` (a worker killed while it checked them must not make
        # the stage run again), and a file the failed attempt replaced no longer matches it
        db.execute("UPDATE jobs SET state=?, error=?, finished_at=? WHERE seq_id=? AND stage=?",
                   (state, error, time.time(), seq_id, stage))
        self._event(seq_id, stage, "failed" if state == FAILED else "retry", worker, error)
        if state == FAILED:
            # the later stages of this sequence cannot run: say why instead of leaving them pending
            db.execute(
                "UPDATE jobs SET state='failed', error=? WHERE seq_id=? AND stage_order >"
                " (SELECT stage_order FROM jobs WHERE seq_id=? AND stage=?) AND state='pending'",
                (f"not run: {stage} failed", seq_id, seq_id, stage))
        return state


def open_existing(output_root: Path, read_only: bool = False) -> Ledger:
    """The ledger of an output root that must already have one (status, export; the report
    reads it with `read_only`, taking no write lock)."""
    path = Path(output_root) / LEDGER_NAME
    if not path.is_file():
        raise EndoMDError("no ledger here (run `endomd-batch process` first)", path)
    return Ledger(path, read_only=read_only)
