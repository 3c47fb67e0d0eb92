#!/usr/bin/env python
"""Fault injection at cohort scale: `process` on a 3-sequence synthetic cohort under SIGKILLs,
a Ray worker killed mid-job and a disk that fills up during a SLAM checkpoint.

1. kills: >= --kills SIGKILLs (default 24) at random moments of a job (a worker holding one,
   chosen at random; or the whole command), and inside named windows (`endomd_batch.faults`,
   held until killed): a checkpoint written but not renamed, the mesh written but not renamed,
   a ledger transaction written but not committed. The command is rerun after each ending until
   the cohort is done; then: outputs equal an uninterrupted run's, no temporary file is left,
   every job recorded `ran` exactly once (nothing done was done again).
2. ray: the cohort on a local Ray (`--executor ray`); the Ray worker running a SLAM job is
   SIGKILLed: the job is retried and the cohort completes with the uninterrupted outputs.
3. disk full: one sequence with its output root on a small tmpfs (needs root's mount; skipped
   with the reason otherwise). At the second checkpoint the disk is filled: one `error:` line,
   the first checkpoint intact; after the space is freed a rerun resumes from it to the
   uninterrupted outputs.

    .venv/bin/python scripts/benchmark_faults.py [--frames 16] [--kills 24] [--seed 0]
"""

from __future__ import annotations

import argparse
import random
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from cohortfactory import assert_same_outputs, make_dataset, write_cohort  # noqa: E402
from faultkit import (  # noqa: E402
    FaultyCommand,
    check_cohort,
    disk_full_during_checkpoint,
    fault_env,
    kill,
    plan_kills,
    process_cmd,
    ray_task_pids,
    running_jobs,
)

IDS = ["tiny_000", "tiny_001", "tiny_002"]
RETRIES = "10"  # kills cost attempts; a job must not run out of them inside one command


@dataclass
class Row:
    scenario: str
    kills: str
    resumes: str
    compared: str
    result: str
    seconds: float


def _run(cmd, env, log: Path, timeout=600) -> subprocess.CompletedProcess:
    with open(log, "w") as fh:
        return subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, timeout=timeout)


def _compare(ref: Path, root: Path, ids: list[str]) -> int:
    return sum(assert_same_outputs(ref / i, root / i) for i in ids)


def kill_scenario(work: Path, data: Path, ref: Path, n_kills: int, rng: random.Random) -> Row:
    manifest = write_cohort(work, data, IDS, out="faulty")
    faulty = FaultyCommand(work, manifest, rng, RETRIES)
    done: list[str] = []
    missed: list[str] = []
    t0 = time.monotonic()
    for kind in plan_kills(n_kills, rng):
        for _ in range(3):  # the command may end before the moment comes: a new one
            hit = faulty.kill(kind)
            if hit is not None:
                done.append(hit)
                print(f"kill {len(done):2d}: {hit}", flush=True)
                break
        else:
            missed.append(kind)
            print(f"kill {kind}: its moment did not come in 3 tries", flush=True)
    faulty.finish()
    commands, finals = faulty.commands, 0
    while True:  # no faults now: rerun until the cohort is done
        commands += 1
        finals += 1
        res = _run(process_cmd(manifest), fault_env(None, faulty.flags),
                   work / f"faulty_run{commands:02d}.log")
        if res.returncode == 0 or finals >= 3:
            break
    seconds = time.monotonic() - t0
    time.sleep(0.5)
    root = faulty.root
    chk = check_cohort(root)
    assert res.returncode == 0, f"cohort not done after {commands} commands"
    assert chk.states == {"done"} and chk.n_jobs == 15, chk
    assert not chk.leftovers, chk.leftovers
    assert not chk.ran_more_than_once and chk.n_ran + len(chk.found_done) == 15, chk
    compared = _compare(ref, root, IDS)
    kinds: dict[str, int] = {}
    for k in done:
        kinds[k.split(":")[0]] = kinds.get(k.split(":")[0], 0) + 1
    if missed:
        print("windows not reached:", missed)
    return Row(f"SIGKILL ({', '.join(f'{n} {k}' for k, n in sorted(kinds.items()))})",
               f"{len(done)}", f"{commands - 1} commands rerun, {chk.retries} job retries",
               f"{compared} files, 3 sequences: identical",
               "all done; no temporaries; every job ran once", seconds)


def ray_scenario(work: Path, data: Path, ref: Path, rng: random.Random) -> Row:
    manifest = write_cohort(work, data, IDS, out="ray")
    root = work / "ray"
    t0 = time.monotonic()
    log = open(work / "ray.log", "w")
    proc = subprocess.Popen(process_cmd(manifest, "--executor", "ray"), stdout=log,
                            stderr=log, env=fault_env(None, work), start_new_session=True)
    killed = None
    while proc.poll() is None and killed is None:
        slam = [j for j in running_jobs(root) if j[1] == "slam"]
        tasks = ray_task_pids(proc.pid)
        if slam and tasks:
            time.sleep(rng.uniform(0.5, 2.0))  # a moment into the job
            tasks = ray_task_pids(proc.pid)
            if tasks and kill(tasks[0]):
                killed = tasks[0]
        time.sleep(0.05)
    rc = proc.wait(timeout=600)
    log.close()
    seconds = time.monotonic() - t0
    chk = check_cohort(root)
    assert killed is not None, "no Ray task was seen running"
    assert rc == 0 and chk.states == {"done"}, (rc, chk)
    assert chk.retries >= 1, "the killed task was not retried"
    compared = _compare(ref, root, IDS)
    return Row("Ray worker SIGKILLed mid-job (local Ray)", "1", f"{chk.retries} job retry",
               f"{compared} files, 3 sequences: identical", "done", seconds)


def tmpfs_scenario(work: Path, data: Path, ref: Path) -> Row:
    manifest = write_cohort(work, data, IDS[:1], out="tmpfs/out")
    r = disk_full_during_checkpoint(work, manifest, work / "tmpfs", IDS[0],
                                    lambda root: _compare(ref, root, IDS[:1]))
    name = "disk full during checkpoint 2 (64 MB tmpfs output root, 1 sequence)"
    if r.skipped:
        return Row(name, "-", "-", "-", f"skipped: {r.skipped}", 0.0)
    assert r.rc_full == 2 and len(r.error_lines) == 1, r.stderr[-2000:]
    assert "disk full" in r.error_lines[0] and "Traceback" not in r.stderr, r.error_lines
    assert r.previous_loads and r.checkpoints_after == r.checkpoints_before, r
    assert not r.leftovers, r.leftovers
    assert r.rc_resume == 0 and f"resumed after frame {r.n_previous}" in r.slam_note, r
    print("disk full:", r.error_lines[0])
    return Row(name, "-", f"1 rerun, resumed after frame {r.n_previous}",
               f"{r.compared} files: identical",
               f"one error line; checkpoint {r.checkpoints_before[0]} intact", r.seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/endomd_benchmark_faults"))
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--kills", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--no-tmpfs", action="store_true")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = args.work
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    data = work / "data"
    make_dataset(data, 3, frames=args.frames)
    t0 = time.monotonic()
    res = _run(process_cmd(write_cohort(work, data, IDS, out="ref")), fault_env(None, work),
               work / "ref.log")
    assert res.returncode == 0, (work / "ref.log").read_text()[-2000:]
    rows = [Row(f"uninterrupted reference (3 × {args.frames} frames, 80×64, 2 workers)",
                "0", "-", "-", "done", time.monotonic() - t0)]
    rows.append(kill_scenario(work, data, work / "ref", args.kills, rng))
    if not args.no_ray:
        try:
            import ray  # noqa: F401
            rows.append(ray_scenario(work, data, work / "ref", rng))
        except ImportError:
            rows.append(Row("Ray worker killed", "-", "-", "-", "skipped: ray not installed",
                            0.0))
    if not args.no_tmpfs:
        rows.append(tmpfs_scenario(work, data, work / "ref"))
    print()
    print("| scenario | kills | resumes | outputs compared | result | seconds |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r.scenario} | {r.kills} | {r.resumes} | {r.compared} | {r.result} | "
              f"{r.seconds:.1f} |")


if __name__ == "__main__":
    main()
