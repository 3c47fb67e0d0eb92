"""Reading the job ledger: its jobs, their output records and the event history, on one
connection; also the look that takes no write lock (the report's). `batch.ledger.Ledger` adds
opening for writing, the schema's migration and the queue's writes."""

from __future__ import annotations

import contextlib
import json
import sqlite3
from pathlib import Path
from typing import TypeVar

from endomd_batch.batch.ledger_rows import SCHEMA_VERSION, JobRow
from endomd_batch.errors import EndoMDError
from endomd_batch.job.records import OutputRecord

_Reader = TypeVar("_Reader", bound="LedgerReader")


class LedgerReader:
    """The ledger's reads on `self.db` (rows as `sqlite3.Row`), and its closing."""

    path: Path
    db: sqlite3.Connection

    def _open_read_only(self) -> None:
        """A look at the ledger that takes no write lock (the report): no schema set-up, no
        migration; a ledger of another schema is an error, as for a writer."""
        try:
            self.db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=60.0,
                                      isolation_level=None)
            self.db.row_factory = sqlite3.Row
            row = self.db.execute(
                "SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise EndoMDError(f"cannot open the ledger ({exc})", self.path) from None
        version = row[0] if row else None
        if version != str(SCHEMA_VERSION):
            raise EndoMDError(f"ledger schema {version} is not {SCHEMA_VERSION}", self.path)

    def close(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            self.db.close()

    def __enter__(self: _Reader) -> _Reader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def has_open_jobs(self, seq_ids: list[str]) -> bool:
        """Whether any job of these sequences is still pending or running."""
        row = self.db.execute(
            "SELECT COUNT(*) FROM jobs WHERE state IN ('pending', 'running')"
            " AND seq_id IN (SELECT value FROM json_each(?))", (json.dumps(seq_ids),)).fetchone()
        return row[0] > 0

    @staticmethod
    def _outputs(db: sqlite3.Connection, seq_id: str, stage: str) -> tuple[OutputRecord, ...]:
        return tuple(OutputRecord(r["path"], r["size"], r["sha256"], r["mtime_ns"], r["inode"])
                     for r in db.execute(
            "SELECT path, size, sha256, mtime_ns, inode FROM outputs WHERE seq_id=? AND stage=? "
            "ORDER BY path",
            (seq_id, stage)))

    def jobs(self, seq_ids: list[str] | None = None) -> list[JobRow]:
        q = "SELECT * FROM jobs"
        args: tuple = ()
        if seq_ids is not None:
            q += " WHERE seq_id IN (SELECT value FROM json_each(?))"
            args = (json.dumps(seq_ids),)
        rows = self.db.execute(q + " ORDER BY seq_order, seq_id, stage_order", args).fetchall()
        return [JobRow(**{k: r[k] for k in JobRow.__dataclass_fields__}) for r in rows]

    def outputs(self, seq_id: str, stage: str) -> tuple[OutputRecord, ...]:
        return self._outputs(self.db, seq_id, stage)

    def events(self, event: str | None = None) -> list[sqlite3.Row]:
        if event is None:
            return self.db.execute("SELECT * FROM events ORDER BY id").fetchall()
        return self.db.execute("SELECT * FROM events WHERE event=? ORDER BY id",
                               (event,)).fetchall()
