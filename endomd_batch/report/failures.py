"""What went wrong per sequence, from the cohort's job ledger (`ledger.sqlite`), for the report:
a sequence whose job failed shows that job's error instead of its thumbnails and figures."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from endomd_batch.batch.ledger import FAILED, FINISHED, open_existing
from endomd_batch.errors import EndoMDError
from endomd_batch.outputs_contract import LEDGER_NAME


@dataclass(frozen=True)
class SequenceState:
    seq_id: str
    failed: bool
    message: str  # "stage: error" of the first failed stage, or what has not finished


def ledger_states(output_root: Path) -> tuple[dict[str, SequenceState], str | None]:
    """Per sequence in the ledger that has not finished every stage: its state. Second value:
    why the ledger could not be read (None when there is no ledger or it was read)."""
    if not (Path(output_root) / LEDGER_NAME).is_file():
        return {}, None
    try:
        ledger = open_existing(output_root, read_only=True)  # no write lock for a look
    except EndoMDError as exc:
        return {}, str(exc)
    try:
        jobs = ledger.jobs()
    finally:
        ledger.close()
    by_seq: dict[str, list] = {}
    for j in jobs:
        by_seq.setdefault(j.seq_id, []).append(j)
    out: dict[str, SequenceState] = {}
    for seq, js in by_seq.items():
        failed = [j for j in js if j.state == FAILED]
        # the cause, not the "not run: <stage> failed" notes on the stages after it
        cause = next((j for j in failed if not (j.error or "").startswith("not run:")),
                     failed[0] if failed else None)
        if cause is not None:
            out[seq] = SequenceState(seq, True, f"{cause.stage}: {cause.error or 'failed'}")
        elif any(j.state not in FINISHED for j in js):
            left = ", ".join(f"{j.stage} {j.state}" for j in js if j.state not in FINISHED)
            out[seq] = SequenceState(seq, False, f"not finished ({left})")
    return out, None
