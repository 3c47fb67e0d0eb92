"""Fault injection against a running `process` command: find its workers and the jobs they hold,
SIGKILL them at random moments or inside a named window (`endomd_batch.faults`: a held point is
a flag file; the driver kills the holder, or lets it go on), kill Ray's task workers, and check a
finished cohort (every job ran exactly once, no temporary file left).

Shared by tests/test_cohort_faults.py and scripts/benchmark_faults.py.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass, field
from fnmatch import fnmatch
from pathlib import Path

from endomd_batch.faults import ENV, ENV_DIR

ENV_BASE = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", COLUMNS="250")

# the named windows: (fault point, detail glob) held in every process of a faulty command
WINDOWS = {"checkpoint write": ("atomic", "*.pt"), "mesh export": ("atomic", "mesh.ply"),
           "ledger commit": ("ledger.commit", "*")}


def process_cmd(manifest: Path, *args: str, workers: int = 2) -> list[str]:
    return [sys.executable, "-m", "endomd_batch", "process", str(manifest), "--workers",
            str(workers), *args]


def fault_env(rules: str | None, flag_dir: Path) -> dict[str, str]:
    env = dict(ENV_BASE)
    if rules:
        env[ENV] = rules
        env[ENV_DIR] = str(flag_dir)
    return env


def children(pid: int) -> list[int]:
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


def running_jobs(root: Path) -> list[tuple[str, str, int]]:
    try:
        db = sqlite3.connect(f"file:{root / 'ledger.sqlite'}?mode=ro", uri=True, timeout=5)
        try:
            return db.execute("SELECT seq_id, stage, pid FROM jobs WHERE state='running'"
                              ).fetchall()
        finally:
            db.close()
    except sqlite3.Error:
        return []


def held_by(root: Path, pids: list[int]) -> list[tuple[str, str, int]]:
    return [j for j in running_jobs(root) if j[2] in pids]


@dataclass(frozen=True)
class Held:
    pid: int
    point: str
    detail: str
    flag: Path

    def release(self) -> None:
        self.flag.unlink(missing_ok=True)


def wait_held(flag_dir: Path, proc: subprocess.Popen, timeout_s: float) -> Held | None:
    """The first process holding at a fault point (its flag file), or None (timeout, or the
    command ended first)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and proc.poll() is None:
        for flag in sorted(Path(flag_dir).glob("*.held")):
            point, pid, _ = flag.name.rsplit(".", 2)
            try:
                detail = flag.read_text().strip()
            except OSError:
                continue
            return Held(int(pid), point, detail, flag)
        time.sleep(0.02)
    return None


def kill(pid: int) -> bool:
    try:
        os.kill(pid, signal.SIGKILL)
        return True
    except ProcessLookupError:
        return False


def descendants(pid: int) -> set[int]:
    """Every process below `pid` (Ray's workers are children of its raylet, a child of the
    driver that started the local Ray)."""
    parent: dict[int, int] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                parent[int(p.name)] = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, par in parent.items() if par in frontier} - out
        out |= frontier
    return out


def ray_task_pids(under: int) -> list[int]:
    """Ray worker processes below `under` executing a task now (Ray titles them
    `ray::<function>`, idle ones `ray::IDLE`); other users' Ray instances are left alone."""
    out = []
    for pid in sorted(descendants(under)):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(
                errors="replace")
        except OSError:
            continue
        if cmd.startswith("ray::") and "_task" in cmd:
            out.append(pid)
    return out


@dataclass
class CohortCheck:
    states: set[str] = field(default_factory=set)
    n_jobs: int = 0
    n_ran: int = 0  # jobs with a `ran` event
    ran_more_than_once: list[tuple[str, str, int]] = field(default_factory=list)
    retries: int = 0
    leftovers: list[Path] = field(default_factory=list)
    # jobs done without a `ran` event but found complete (`unchanged`): killed after the work
    # landed and before the ledger said so (e.g. an ingest whose store was renamed into place);
    # the rerun finds the work done and does not redo it
    found_done: list[tuple[str, str]] = field(default_factory=list)


def check_cohort(root: Path) -> CohortCheck:
    """What a finished cohort's ledger and folder say: job states, jobs that recorded `ran` more
    than once (work done twice), retries, temporaries left (`.part` files, fault flags)."""
    db = sqlite3.connect(root / "ledger.sqlite")
    try:
        states = [s for (s,) in db.execute("SELECT state FROM jobs")]
        ran = db.execute("SELECT seq_id, stage, COUNT(*) FROM events WHERE event='ran'"
                         " GROUP BY seq_id, stage").fetchall()
        unchanged = db.execute("SELECT DISTINCT seq_id, stage FROM events"
                               " WHERE event='unchanged'").fetchall()
        retries = db.execute("SELECT COUNT(*) FROM events WHERE event='retry'").fetchone()[0]
    finally:
        db.close()
    leftovers = [p for p in root.rglob("*") if ".part" in p.name or p.name.endswith(".held")]
    did_run = {(r[0], r[1]) for r in ran}
    return CohortCheck(set(states), len(states), len(ran), [r for r in ran if r[2] != 1],
                       retries, leftovers, [u for u in unchanged if u not in did_run])


def temp_of(root: Path, name: str) -> bool:
    return any(root.rglob(f".{name}.*.part*"))


def plan_kills(n: int, rng: random.Random) -> list[str]:
    """n kills: 3 in each named window and 2 of the whole command, the rest random. The
    checkpoint windows come first (they exist only while SLAM work is left), then the mesh's,
    then the ledger's (always there); a random or command kill between any two."""
    named = ["checkpoint write"] * 3 + ["mesh export"] * 3 + ["ledger commit"] * 3
    rest = ["command"] * 2 + ["random"] * max(0, n - len(named) - 2)
    rng.shuffle(rest)
    out = []
    while named or rest:
        for src in (named, rest):
            if src:
                out.append(src.pop(0))
    return out


class FaultyCommand:
    """Runs the faulty command (restarted whenever it ends) and kills inside it."""

    def __init__(self, work: Path, manifest: Path, rng: random.Random, retries: str = "10",
                 out: str = "faulty"):
        self.work, self.manifest, self.rng, self.retries = work, manifest, rng, retries
        self.root, self.flags = work / out, work / "flags"
        self.flags.mkdir(exist_ok=True)
        self.proc: subprocess.Popen | None = None
        self.log = None
        self.commands = 0

    def alive(self) -> subprocess.Popen:
        if self.proc is None or self.proc.poll() is not None:
            self.commands += 1
            if self.log is not None:
                self.log.close()
            self.log = open(self.work / f"faulty_run{self.commands:02d}.log", "w")
            # every process of it holds once at each window; a window not wanted now is let go
            # (the first mesh, one of the first 3 checkpoints, a random ledger transaction)
            rules = (f"atomic:*.pt@{self.rng.randint(1, 3)}=hold;atomic:mesh.ply=hold;"
                     f"ledger.commit@{self.rng.randint(2, 30)}=hold")
            self.proc = subprocess.Popen(process_cmd(self.manifest, "--retries", self.retries),
                                         stdout=self.log, stderr=self.log,
                                         env=fault_env(rules, self.flags),
                                         start_new_session=True)
        return self.proc

    def _flags(self, want: tuple[str, str] | None):
        """Release every holder except one at `want`, which is returned (or None)."""
        for flag in sorted(self.flags.glob("*.held")):
            point = flag.name.rsplit(".", 2)[0]
            try:
                detail = flag.read_text().strip()
            except OSError:
                continue
            if want is not None and point == want[0] and fnmatch(detail, want[1]):
                return int(flag.name.rsplit(".", 2)[1]), detail, flag
            flag.unlink(missing_ok=True)
        return None

    def _sleep(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self._flags(None)
            time.sleep(0.02)

    def kill(self, kind: str, timeout_s: float = 90.0) -> str | None:
        """One kill of this kind; what was hit, or None when its moment did not come."""
        proc = self.alive()
        t_end = time.monotonic() + timeout_s
        if kind in WINDOWS:
            while proc.poll() is None and time.monotonic() < t_end:
                got = self._flags(WINDOWS[kind])
                if got is not None:
                    pid, detail, flag = got
                    temp = WINDOWS[kind][0] != "atomic" or temp_of(self.root, detail)
                    kill(pid)
                    flag.unlink(missing_ok=True)
                    return (f"{kind}: {detail}" if detail else kind) + \
                        ("" if temp else " (temp not seen)") + \
                        (" (the command)" if pid == proc.pid else "")
                time.sleep(0.02)
            return None
        while proc.poll() is None and time.monotonic() < t_end:
            self._flags(None)
            if held_by(self.root, children(proc.pid)):
                break
            time.sleep(0.05)
        self._sleep(self.rng.uniform(0.0, 1.5))
        jobs = held_by(self.root, children(proc.pid))
        if proc.poll() is not None or not jobs:
            return None
        if kind == "command":
            os.killpg(proc.pid, signal.SIGKILL)
            return "command"
        seq, stage, pid = self.rng.choice(jobs)
        return f"random: {seq}/{stage}" if kill(pid) else None

    def finish(self) -> None:
        while self.proc is not None and self.proc.poll() is None:
            self._flags(None)
            time.sleep(0.05)
        if self.log is not None:
            self.log.close()


@dataclass
class DiskFull:
    """What `disk_full_during_checkpoint` saw (skipped: why it could not run)."""

    skipped: str | None = None
    rc_full: int | None = None
    stderr: str = ""
    error_lines: list[str] = field(default_factory=list)
    checkpoints_before: list[str] = field(default_factory=list)
    checkpoints_after: list[str] = field(default_factory=list)
    previous_loads: bool = False
    n_previous: int | None = None
    leftovers: list[Path] = field(default_factory=list)
    rc_resume: int | None = None
    slam_note: str = ""
    compared: int = 0
    seconds: float = 0.0


def disk_full_during_checkpoint(work: Path, manifest: Path, mnt: Path, seq: str,
                                compare, size: str = "64m") -> DiskFull:
    """`manifest`'s output root is `mnt/out`, one sequence `seq`. Mount a tmpfs of `size` at
    `mnt`, run `process --retries 0` holding at the SLAM's second checkpoint, fill the disk
    there (less free than half a checkpoint), let it go on; then free the space, rerun, and
    `compare(root)` (→ files compared) before unmounting."""
    import torch

    out = DiskFull()
    mnt.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        why = (res.stderr.strip() or f"exit code {res.returncode}").splitlines()[0]
        out.skipped = f"mount -t tmpfs not permitted here ({why})"
        return out
    try:
        root, flags = mnt / "out", work / "flags_tmpfs"
        proc = subprocess.Popen(process_cmd(manifest, "--retries", "0"),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env=fault_env("checkpoint.save@2=hold", flags))
        held = wait_held(flags, proc, 240)
        if held is None:
            proc.kill()
            out.stderr = proc.communicate()[1]
            return out
        ckpts = root / seq / "online" / "checkpoints"  # the SLAM's, with the hindsight pass on
        if not ckpts.is_dir():
            ckpts = root / seq / "checkpoints"
        before = sorted(ckpts.glob("*.pt"))
        out.checkpoints_before = [p.name for p in before]
        free = shutil.disk_usage(mnt).free
        half = before[0].stat().st_size // 2 if before else 4096
        with open(mnt / "filler", "wb") as fh:  # leaves room for the ledger's few pages only
            fh.write(b"\0" * max(0, free - half))
        held.release()
        out.stderr = proc.communicate(timeout=300)[1]
        out.rc_full = proc.returncode
        out.error_lines = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
        out.checkpoints_after = sorted(p.name for p in ckpts.glob("*.pt"))
        out.leftovers = [p for p in root.rglob("*") if ".part" in p.name]
        if before:
            try:
                blob = torch.load(before[0], map_location="cpu", weights_only=True)
                out.previous_loads = True
                out.n_previous = int(blob["header"]["n_processed"])
            except Exception:  # noqa: BLE001 — reported as previous_loads False
                pass
        (mnt / "filler").unlink()
        res = subprocess.run(process_cmd(manifest), capture_output=True, text=True,
                             env=fault_env(None, flags), timeout=300)
        out.rc_resume = res.returncode
        if res.returncode == 0:
            db = sqlite3.connect(root / "ledger.sqlite")
            try:
                out.slam_note = db.execute(
                    "SELECT note FROM jobs WHERE stage='slam'").fetchone()[0] or ""
            finally:
                db.close()
            out.compared = compare(root)
        else:
            out.stderr += res.stderr
        out.seconds = time.monotonic() - t0
        return out
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
