"""A rerun of an unchanged cohort whose recorded outputs total ≥ 2 GB: how long its skip
decisions take (issue 23: every rerun hashed every recorded output in full before a stage
could skip — seconds per GB on real stores).

A tiny synthetic cohort (3 sequences, 10 frames at 80×64, cpu.yaml with 2 mapping steps) is
processed once; then each sequence's frame store is made large the way a real C3VDv2 store is
(an extra dataset of incompressible bytes inside `frames.h5`, `--pad-mb` each; the store's
identity — its attributes, which the later stages key on — is unchanged) and the ledger's
record of it is rewritten as ingest would have written it (size, sha256, stat). Then:

  process rerun       the whole `process` command, every stage `unchanged`
  status --verify     the full check (hashes every recorded file): what a rerun cost before

    .venv/bin/python scripts/benchmark_rerun.py [--pad-mb 700] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", COLUMNS="200")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "endomd_batch", *args], capture_output=True,
                         text=True, env=env)
    return time.perf_counter() - t0, res


def main() -> int:
    import h5py
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from endomd_batch.data.synth import SynthSpec, generate_sequence
    from endomd_batch.job.records import record

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pad-mb", type=int, default=700)
    ap.add_argument("--work", type=Path, default=Path("/tmp/endomd-rerun"))
    args = ap.parse_args()
    work, data = args.work, args.work / "data"
    ids = [f"big_{i:03d}" for i in range(3)]
    for i, name in enumerate(ids):
        if not (data / name).is_dir():
            generate_sequence(data, SynthSpec(name=name, frames=10, width=80, height=64, seed=i,
                                              flush_count=0, drop_count=1, debris_count=0))
    cfg = {"extends": str(ROOT / "configs" / "cpu.yaml"), "device": "cpu",
           "ingest": {"width_px": 80, "height_px": 64, "workers": 1},
           "mapping": {"iterations": 2}, "decomposition": {"transient_per_frame": 50}}
    (work / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    manifest = work / "manifest.yaml"
    manifest.write_text(yaml.safe_dump({"cohort": "big", "dataset_root": str(data),
                                        "output_root": str(work / "out"),
                                        "config": str(work / "tiny.yaml"),
                                        "sequences": [{"id": i} for i in ids]}))
    first_s, res = _run(["process", str(manifest), "--workers", "1"])
    if res.returncode:
        print(res.stderr[-2000:])
        return 1
    rng = np.random.default_rng(0)
    chunk = 64 << 20
    db = sqlite3.connect(work / "out" / "ledger.sqlite")
    for name in ids:
        out = work / "out" / name
        with h5py.File(out / "frames.h5", "r+") as f:
            if "benchmark_padding" not in f:
                n = args.pad_mb << 20
                ds = f.create_dataset("benchmark_padding", (n,), np.uint8)
                for off in range(0, n, chunk):
                    m = min(chunk, n - off)
                    ds[off:off + m] = rng.integers(0, 256, m, dtype=np.uint8)
        for r in record("ingest", out):
            db.execute("UPDATE outputs SET size=?, sha256=?, mtime_ns=?, inode=? "
                       "WHERE seq_id=? AND stage='ingest' AND path=?",
                       (r.size, r.sha256, r.mtime_ns, r.inode, name, r.path))
        db.commit()
    total = db.execute("SELECT SUM(size) FROM outputs").fetchone()[0]
    n_files = db.execute("SELECT COUNT(*) FROM outputs").fetchone()[0]
    db.close()
    rows = []
    for k in range(2):
        s, res = _run(["process", str(manifest), "--workers", "1"])
        db = sqlite3.connect(work / "out" / "ledger.sqlite")
        outcomes = {o for (o,) in db.execute("SELECT outcome FROM jobs")}
        jobs_s = db.execute("SELECT SUM(seconds) FROM jobs").fetchone()[0]
        db.close()
        ok = res.returncode == 0 and outcomes == {"unchanged"}
        rows.append((f"process rerun {k + 1}: the command", s,
                     "every stage unchanged" if ok else f"outcomes {sorted(outcomes)}"))
        rows.append((f"process rerun {k + 1}: the jobs' own time (all skip decisions)",
                     jobs_s, f"{len(ids)} sequences × their stages"))
    s, res = _run(["status", str(work / "out"), "--verify"])
    rows.append(("status --verify (hashes all)", s, res.stdout.strip().splitlines()[-1]))
    table = Table(title=f"Rerun of an unchanged cohort: {n_files} recorded files, "
                        f"{total / 1e9:.2f} GB (first run {first_s:.0f} s)")
    for c in ("command", "seconds", "result"):
        table.add_column(c)
    for name, s, what in rows:
        table.add_row(name, f"{s:.2f}", what)
    Console(width=200).print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
