"""What a stage's runner returns, and the test that skips its job as `unchanged`: the input and
config hashes equal those of the job's last success and every output it recorded then is still
there as recorded (`job.records`); otherwise the damaged files are named in the repair note.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from endomd_batch.fingerprints import store_hash
from endomd_batch.job.records import Damage, describe, verify
from endomd_batch.job.spec import Recorded


@dataclass(frozen=True)
class StageDone:
    """A runner's outcome (ran, unchanged, fallback) and what the ledger records of it."""

    outcome: str
    input_hash: str | None
    config_hash: str | None
    n_frames: int | None = None
    note: str | None = None
    repair: str | None = None


def skip_test(recorded: Recorded, ih: str, ch: str, out: Path, required: list[Path],
              force: bool) -> tuple[bool, list[Damage]]:
    """(unchanged, damage): unchanged when the hashes equal the last success's, the required
    outputs exist and every recorded one is as recorded; `damage` lists the recorded files that
    are missing or differ, also when the job reruns anyway (new inputs or config), so the note
    says so; nothing is checked for a forced job."""
    if force:
        return False, []
    damage = verify(out, recorded.outputs)
    if (recorded.input_hash, recorded.config_hash) != (ih, ch):
        return False, damage
    known = {r.path for r in recorded.outputs}
    damage += [Damage(p.relative_to(out).as_posix(), "missing") for p in required
               if not p.is_file() and p.relative_to(out).as_posix() not in known]
    return not damage, damage


def repair_note(damage: list[Damage]) -> str | None:
    return f"redone: {describe(damage)}" if damage else None


def store_hash_of(store_path: Path) -> str:
    """The frame store's identity (`fingerprints.store_hash`), the input hash every stage after
    ingest starts from."""
    from endomd_batch.data.framestore import FrameStore

    with FrameStore(store_path) as store:
        return store_hash(store.attrs)
