"""Benchmark the local worker queue: a cohort with 1 and 2 CPU workers, fresh output roots.

    .venv/bin/python scripts/benchmark_queue.py            # the demo cohort (manifests/demo.yaml)
    .venv/bin/python scripts/benchmark_queue.py --small    # 4 short sequences (a few minutes)

Prints, per worker count: wall time, SLAM frames/s, the throughput ratio against 1 worker, and
the orchestration overhead as a fraction of SLAM time: ledger calls (claims and records, timed
inside the workers), exports (the TSDF mesh stage) and worker start-up (spawn + imports, once per
worker). SLAM checkpoints are written inside the SLAM stage and are counted in its time.
"cores used" = the workers' CPU time / wall time: on a shared machine it shows how much of the
cores the run actually got ("load before" = the 1-minute load average when the run started).

The second table splits the same costs into CPU time (what a shared machine does not inflate):
per job (the ledger and the export's own work) and per worker, paid once by each worker process
whatever the cohort's size (its start-up, and loading open3d at its first export, which the
workers time apart). The per-worker part is also shown amortised over the real cohort this tool
is for (169 sequences of ~400 frames, SLAM CPU per frame as measured here). "waiting" is the
time workers had nothing ready to run (the next job was held by another worker; on the demo the
third sequence leaves one of two workers idle).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads (see README: threads)
# this checkout's package, not whichever one the environment installed (a script's own folder,
# not the working directory, is what Python puts first on sys.path); the workers inherit it
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from endomd_batch.batch.cohort import RunOptions, run_cohort, synthesize_missing  # noqa: E402
from endomd_batch.batch.ledger import Ledger  # noqa: E402
from endomd_batch.batch.manifest import load_manifest  # noqa: E402
from endomd_batch.outputs_contract import LEDGER_NAME  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
REAL_COHORT_FRAMES = 169 * 400  # C3VDv2: 169 sequences of ~400 frames


def small_manifest(tmp: Path, n: int, frames: int) -> Path:
    """A stand-in for the demo: n short synthetic sequences, same resolution and config."""
    m = {
        "cohort": "bench_small",
        "dataset_root": str(tmp / "data"),
        "output_root": str(tmp / "unused"),
        "config": str(REPO / "configs" / "cpu.yaml"),
        "synthesize": [{"id": f"s{i}", "options": {"frames": frames, "width": 337, "height": 270,
                                                   "seed": i, "flush_count": 1,
                                                   "flush_frames": 4}} for i in range(n)],
        "sequences": [{"id": f"s{i}"} for i in range(n)],
    }
    path = tmp / "small.yaml"
    path.write_text(yaml.safe_dump(m))
    return path


def _collect(events: list) -> dict:
    """Sums over the workers' events: ledger time, start-up, first-use loads (CPU), waiting, and
    per stage the jobs' CPU seconds (their wall seconds come from the ledger)."""
    c = {"ledger": 0.0, "startup": 0.0, "startup_cpu": 0.0, "first_use_cpu": 0.0,
         "waiting": 0.0, "stage_cpu": {}}
    for ev in events:
        c["ledger"] += ev.ledger_s
        c["first_use_cpu"] += ev.first_use_cpu_s
        if ev.kind == "ready":
            c["startup"] += ev.seconds
            c["startup_cpu"] += ev.cpu_s
        elif ev.kind == "exit":
            c["waiting"] += ev.seconds
        elif ev.kind == "end" and ev.stage is not None:
            c["stage_cpu"][ev.stage] = c["stage_cpu"].get(ev.stage, 0.0) + ev.cpu_s
    return c


def run_once(manifest: Path, out_root: Path, workers: int) -> dict:
    m = load_manifest(manifest)
    m = m.model_copy(update={"output_root": out_root.resolve()})
    events: list = []
    load = os.getloadavg()[0]  # other work on the machine shares the cores
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    outcomes = run_cohort(m, log=lambda s: None, on_event=events.append,
                          options=RunOptions(workers=workers, devices="cpu"))
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the joined worker processes
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    failed = [o for o in outcomes if not o.ok]
    if failed:
        sys.exit(f"benchmark run failed: {failed[0].id}: {failed[0].message}")
    with Ledger(out_root / LEDGER_NAME) as led:
        rows = led.jobs()
    by_stage: dict[str, float] = {}
    frames = 0
    for r in rows:
        by_stage[r.stage] = by_stage.get(r.stage, 0.0) + (r.seconds or 0.0)
        if r.stage == "slam":
            frames += r.n_frames or 0
    return {"workers": workers, "wall": wall, "frames": frames, "stages": by_stage,
            "cpu": cpu, "load": load, **_collect(events)}


def _main_table(results: list[dict], title: str) -> Table:
    base = results[0]["frames"] / results[0]["wall"]
    t = Table(title=title)
    for col in ("workers", "load before", "wall s", "cores used", "SLAM frames", "frames/s",
                "throughput ×", "SLAM s", "export s", "ledger s", "start-up s",
                "overhead % of SLAM", "incl. start-up %"):
        t.add_column(col, justify="right")
    for r in results:
        slam = r["stages"].get("slam", 0.0)
        over = r["ledger"] + r["stages"].get("export", 0.0)
        fps = r["frames"] / r["wall"]
        t.add_row(str(r["workers"]), f"{r['load']:.1f}", f"{r['wall']:.1f}",
                  f"{r['cpu'] / r['wall']:.2f}", str(r["frames"]), f"{fps:.2f}",
                  f"{fps / base:.2f}", f"{slam:.1f}", f"{r['stages'].get('export', 0.0):.1f}",
                  f"{r['ledger']:.2f}", f"{r['startup']:.1f}", f"{100 * over / slam:.1f}",
                  f"{100 * (over + r['startup']) / slam:.1f}")
    return t


def _split_table(results: list[dict]) -> Table:
    t = Table(title="the same costs in CPU seconds: per job, and per worker (paid once)")
    for col in ("workers", "SLAM CPU s", "export work CPU s", "ledger s", "per-job % of SLAM",
                "start-up CPU s", "open3d load CPU s", "per-worker s", "all-in % of SLAM",
                "per-worker % at 169×400 fr", "waiting s"):
        t.add_column(col, justify="right")
    for r in results:
        slam = r["stage_cpu"].get("slam", 0.0)
        export_work = r["stage_cpu"].get("export", 0.0) - r["first_use_cpu"]
        per_job = export_work + r["ledger"]
        fixed = r["startup_cpu"] + r["first_use_cpu"]
        real_slam = slam / r["frames"] * REAL_COHORT_FRAMES
        t.add_row(str(r["workers"]), f"{slam:.1f}", f"{export_work:.2f}", f"{r['ledger']:.2f}",
                  f"{100 * per_job / slam:.1f}", f"{r['startup_cpu']:.1f}",
                  f"{r['first_use_cpu']:.1f}", f"{fixed:.1f}",
                  f"{100 * (per_job + fixed) / slam:.1f}", f"{100 * fixed / real_slam:.3f}",
                  f"{r['waiting']:.1f}")
    return t


def _stage_table(results: list[dict]) -> Table:
    stages = sorted({s for r in results for s in r["stages"]})
    st = Table(title="seconds per stage (summed over sequences): wall / CPU")
    st.add_column("workers", justify="right")
    for s in stages:
        st.add_column(s, justify="right")
    for r in results:
        st.add_row(str(r["workers"]), *(f"{r['stages'].get(s, 0.0):.1f} / "
                                        f"{r['stage_cpu'].get(s, 0.0):.1f}" for s in stages))
    return st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="4 short sequences instead of the demo")
    ap.add_argument("--sequences", type=int, default=4, help="--small: how many sequences")
    ap.add_argument("--frames", type=int, default=24, help="--small: frames per sequence")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    console = Console(width=160)
    with tempfile.TemporaryDirectory(prefix="bench_queue_") as tmp_s:
        tmp = Path(tmp_s)
        manifest = (small_manifest(tmp, args.sequences, args.frames) if args.small
                    else REPO / "manifests" / "demo.yaml")
        synthesize_missing(load_manifest(manifest), log=console.print)  # not timed
        results = []
        for n in args.workers:
            console.print(f"running with {n} worker(s)…")
            results.append(run_once(manifest, tmp / f"out_w{n}", n))
    title = (f"queue benchmark ({'small stand-in' if args.small else 'demo cohort'}, "
             f"{os.cpu_count()} CPUs)")
    for table in (_main_table(results, title), _split_table(results), _stage_table(results)):
        console.print(table)


if __name__ == "__main__":
    main()
