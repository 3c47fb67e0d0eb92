"""A job's output records (size + sha256 of each file its stage owns) and their check.

Every file belongs to exactly one stage (`outputs_contract.STAGE_FILES`), so a damaged file
names the stage that redoes it. The match stage records nothing: its matcher cache
(`frames.matches.<key>.h5`) is also written by the SLAM (the pairs it matches), holds only
derivable data and is read back in full, and dropped when damaged, before each use
(`job.stages.drop_damaged_cache`). Files the `report` command adds (plots, HTML) belong to no
stage and are not recorded.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from endomd_batch.fingerprints import file_sha256
from endomd_batch.outputs_contract import refine_enabled, stage_files


@dataclass(frozen=True)
class OutputRecord:
    """One file a job wrote, as the ledger keeps it (path relative to the sequence folder), with
    its stat when recorded (None in records from before schema 4)."""

    path: str
    size: int
    sha256: str
    mtime_ns: int | None = None
    inode: int | None = None

    def to_dict(self) -> dict:
        return {"path": self.path, "size": self.size, "sha256": self.sha256,
                "mtime_ns": self.mtime_ns, "inode": self.inode}

    @classmethod
    def from_dict(cls, d: dict) -> OutputRecord:
        opt = lambda k: None if d.get(k) is None else int(d[k])  # noqa: E731
        return cls(str(d["path"]), int(d["size"]), str(d["sha256"]), opt("mtime_ns"),
                   opt("inode"))

    def same_stat(self, st: os.stat_result) -> bool:
        """Whether the file's size, mtime and inode are the recorded ones: any write through
        the file system moves the mtime, and a replacement (a copy, an atomic rename) the
        inode, so the file is what was recorded unless someone reset its mtime on purpose."""
        return (self.mtime_ns is not None and st.st_size == self.size
                and st.st_mtime_ns == self.mtime_ns and st.st_ino == self.inode)


@dataclass(frozen=True)
class Damage:
    """A recorded output that is not what was recorded."""

    path: str  # relative to the sequence folder
    problem: str  # "missing" | "size 120 B, recorded 4100 B" | "content differs … (same size)"

    def __str__(self) -> str:
        return f"{self.path} {self.problem}"


def owned_files(stage: str, out_dir: Path, refine: bool = False) -> list[Path]:
    """The files of this stage that exist in a sequence folder now, sorted (`refine`: the run
    has the hindsight pass on, see outputs_contract.stage_files)."""
    out_dir = Path(out_dir)
    found: set[Path] = set()
    for pattern in stage_files(stage, refine):
        found.update(p for p in out_dir.glob(pattern) if p.is_file())
    return sorted(found)


def _record(p: Path, out_dir: Path) -> OutputRecord:
    before = p.stat()
    digest = file_sha256(p)
    st = p.stat()
    same = (st.st_mtime_ns, st.st_ino, st.st_size) == (before.st_mtime_ns, before.st_ino,
                                                      before.st_size)
    # a file that changed while it was hashed keeps no stat: the next check hashes it
    return OutputRecord(p.relative_to(out_dir).as_posix(), st.st_size, digest,
                        st.st_mtime_ns if same else None, st.st_ino if same else None)


def record(stage: str, out_dir: Path, refine: bool = False) -> tuple[OutputRecord, ...]:
    """Size, sha256 and stat of every file the stage owns (call it after the stage wrote
    them)."""
    out_dir = Path(out_dir)
    return tuple(_record(p, out_dir) for p in owned_files(stage, out_dir, refine))


def verify(out_dir: Path, records: Iterable[OutputRecord], full: bool = False) -> list[Damage]:
    """Every recorded file that is missing or differs. Size first (a truncated gigabyte store
    costs a stat); then, unless `full`, a file whose size, mtime and inode are the recorded
    ones is taken as recorded (the skip decision of a rerun: a stat per file, whatever the
    cohort's size); otherwise its hash is compared (`status --verify`: always)."""
    out_dir = Path(out_dir)
    damage = []
    for r in records:
        p = out_dir / r.path
        try:
            st = p.stat()
        except FileNotFoundError:
            damage.append(Damage(r.path, "missing"))
            continue
        size = st.st_size
        if not full and r.same_stat(st):
            continue
        if size != r.size:
            damage.append(Damage(r.path, f"size {size} B, recorded {r.size} B"))
        elif file_sha256(p) != r.sha256:
            damage.append(Damage(r.path, "content differs from the ledger's (same size)"))
    return damage


def describe(damage: list[Damage], limit: int = 3) -> str:
    """'static_gaussians.ply size 1000 B, recorded 54012 B; +2 more' for a ledger note."""
    text = "; ".join(str(d) for d in damage[:limit])
    return text + (f"; +{len(damage) - limit} more" if len(damage) > limit else "")


@dataclass(frozen=True)
class FileProblem:
    """One problem `status --verify` reports: a damaged file, or a job with nothing recorded."""

    seq_id: str
    stage: str
    path: Path  # the file (absolute), or the sequence folder for an unrecorded job
    problem: str

    def line(self) -> str:
        return f"{self.path}: {self.problem} ({self.seq_id}/{self.stage} output)"


def stage_writes_files(stage: str, config: dict | None) -> bool:
    """Whether a finished job of `stage` run with `config` (a resolved config, model_dump in
    json mode) leaves files to record: every stage with files in the contract, except an export
    with the mesh disabled (it writes nothing and removes an earlier mesh), and a coverage stage
    disabled or without a mesh to ray-cast."""
    if not stage_files(stage, refine_enabled(config)):
        return False
    if config is None:
        return True
    mesh = bool(config.get("export", {}).get("mesh", True))
    if stage == "export":
        return mesh
    if stage == "coverage":
        return mesh and bool(config.get("coverage", {}).get("enabled", True))
    return True


def verify_cohort(jobs: Iterable[tuple[str, str, Path, tuple[OutputRecord, ...], dict | None]],
                  ) -> tuple[int, list[FileProblem]]:
    """Check finished jobs' files: (files checked, problems). `jobs`: (sequence, stage, its
    output folder, the ledger's records, the job's config or None). A job that writes files
    (`stage_writes_files`) but has no records (finished under a ledger from before output
    records) is a problem too: it cannot be verified."""
    checked, problems = 0, []
    for seq_id, stage, out_dir, records, config in jobs:
        if not records:
            if stage_writes_files(stage, config):
                problems.append(FileProblem(seq_id, stage, Path(out_dir),
                                            "no output records in the ledger (finished before "
                                            "they were kept; rerun process to record them)"))
            continue
        checked += len(records)
        problems += [FileProblem(seq_id, stage, Path(out_dir) / d.path, d.problem)
                     for d in verify(out_dir, records, full=True)]
    return checked, problems
