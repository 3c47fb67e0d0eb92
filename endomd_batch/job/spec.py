"""What a job is (`JobSpec`: JSON-able, what the ledger stores and Ray ships), what it returns
(`JobResult`) and what it is compared against (`Recorded`: the ledger's record of its last
success)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from endomd_batch.job.records import OutputRecord

STAGES = ("ingest", "match", "slam", "refine", "export", "coverage", "evaluate")

Progress = Callable[[int, int | None], None]


@dataclass(frozen=True)
class JobSpec:
    seq_id: str
    stage: str
    seq_dir: str
    out_dir: str
    gt_dir: str | None
    frames: dict[str, Any] | None
    config: dict[str, Any]  # the resolved EndoMDConfig (model_dump, json mode)
    force: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JobSpec:
        return cls(**d)


@dataclass(frozen=True)
class JobResult:
    seq_id: str
    stage: str
    state: str  # done | skipped | failed
    outcome: str  # ran | unchanged | error
    seconds: float
    input_hash: str | None = None
    config_hash: str | None = None
    n_frames: int | None = None
    note: str | None = None
    outputs: list[dict] | None = None  # OutputRecord dicts: what the job's files are now
    repair: str | None = None  # a finished job redone: which recorded output was damaged


@dataclass(frozen=True)
class Recorded:
    """What the ledger holds of a job's last success: its hashes and the files it wrote."""

    input_hash: str | None = None
    config_hash: str | None = None
    outputs: tuple[OutputRecord, ...] = ()

    @classmethod
    def of(cls, value: dict | None) -> Recorded:
        """From `Claim.recorded` (a plain dict: Ray ships it), or None (nothing recorded)."""
        if value is None:
            return cls()
        return cls(value.get("input_hash"), value.get("config_hash"),
                   tuple(OutputRecord.from_dict(o) for o in value.get("outputs") or ()))
