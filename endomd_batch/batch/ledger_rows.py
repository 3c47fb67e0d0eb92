"""The ledger's tables and the rows read from them: the SQL schema, the job states, a job row,
a claimed job and a worker's identity (`batch.ledger` holds the queue's operations)."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass

from endomd_batch.job.records import OutputRecord

SCHEMA_VERSION = 4

PENDING, RUNNING, DONE, FAILED, SKIPPED = "pending", "running", "done", "failed", "skipped"
FINISHED = (DONE, SKIPPED)  # states that let the next stage of the sequence start

SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    seq_id TEXT NOT NULL,
    stage TEXT NOT NULL,
    seq_order INTEGER NOT NULL,
    stage_order INTEGER NOT NULL,
    state TEXT NOT NULL,
    outcome TEXT,              -- ran | unchanged (done jobs)
    attempts INTEGER NOT NULL DEFAULT 0,
    max_attempts INTEGER NOT NULL DEFAULT 3,
    worker TEXT, device TEXT, host TEXT, pid INTEGER,
    claimed_at REAL, heartbeat_at REAL, finished_at REAL, seconds REAL,
    error TEXT,
    note TEXT,                           -- what a finished job did (pairs computed, triangles)
    input_hash TEXT, config_hash TEXT,   -- of the last success: a rerun with equal ones skips
    n_frames INTEGER,
    spec TEXT NOT NULL,                  -- JSON JobSpec: what a worker needs to run it
    repair TEXT,                         -- why the last run redid a finished job (damaged output)
    PRIMARY KEY (seq_id, stage)
);
CREATE TABLE IF NOT EXISTS outputs (     -- what the last success of a job wrote
    seq_id TEXT NOT NULL, stage TEXT NOT NULL,
    path TEXT NOT NULL,                  -- relative to the sequence's output folder
    size INTEGER NOT NULL, sha256 TEXT NOT NULL,
    mtime_ns INTEGER, inode INTEGER,      -- the file's stat when recorded (schema 4): a rerun
                                          -- that finds size, mtime and inode unchanged skips
                                          -- the hash (`status --verify` always hashes)
    PRIMARY KEY (seq_id, path)
);
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY, host TEXT, pid INTEGER, executor TEXT,
    started_at REAL, heartbeat_at REAL, finished_at REAL
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, at REAL NOT NULL, seq_id TEXT, stage TEXT,
    event TEXT NOT NULL, worker TEXT, detail TEXT
);
"""


@dataclass(frozen=True)
class JobRow:
    seq_id: str
    stage: str
    state: str
    outcome: str | None
    attempts: int
    max_attempts: int
    worker: str | None
    device: str | None
    claimed_at: float | None
    finished_at: float | None
    seconds: float | None
    error: str | None
    note: str | None
    input_hash: str | None
    config_hash: str | None
    n_frames: int | None
    spec: str
    repair: str | None


@dataclass(frozen=True)
class Claim:
    """A job a worker now holds: its spec and the hashes of its last success."""

    seq_id: str
    stage: str
    spec: dict
    attempt: int
    input_hash: str | None
    config_hash: str | None
    outputs: tuple[OutputRecord, ...] = ()  # what its last success wrote

    @property
    def recorded(self) -> dict:
        """What `stages.execute` compares against (plain values: Ray ships it)."""
        return {"input_hash": self.input_hash, "config_hash": self.config_hash,
                "outputs": [o.to_dict() for o in self.outputs]}


@dataclass(frozen=True)
class WorkerId:
    name: str
    device: str
    pid: int
    host: str

    @classmethod
    def this_process(cls, name: str, device: str) -> WorkerId:
        return cls(name, device, os.getpid(), socket.gethostname())


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid runs on this host (a zombie counts as dead)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            # the state letter follows the parenthesised command name, which may hold spaces
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True
