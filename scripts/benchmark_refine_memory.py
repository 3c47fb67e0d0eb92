"""Peak memory of the hindsight pass against the recording's length (issue: it streams frames
from the store, so its memory grows with the map, not with the number of frames).

For each length (default 200 and 1,000 frames) one synthetic sequence (drops, debris, a flush
every ~150 frames) is generated, ingested small, run through the online SLAM, then the refine
stage runs twice in a fresh subprocess: once to warm up (imports, the CPU kernel, caches), then
with the kernel's peak-RSS counter reset (/proc/self/clear_refs), so the peak is the pass's own.
Printed per length: Gaussians in the online map, the RSS before the second run, its peak
(VmHWM), and its seconds.

    .venv/bin/python scripts/benchmark_refine_memory.py [--frames 200,1000] [--work DIR]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
OVERRIDES = ["mapping.iterations=3", "refine.enabled=true"]
CHILD = r"""
import json, sys, time
from pathlib import Path
from endomd_batch.config import load_config
from endomd_batch.job.refine_stage import run_refine_stage
store, out, cfg_path, overrides = sys.argv[1:5]
cfg = load_config(cfg_path, overrides.split(";"))

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])

# warm up (imports, the kernel, open3d): then reset the peak, so it is the pass's own
run_refine_stage(Path(store), Path(out), cfg, resume=False)
before = status("VmRSS:")
with open("/proc/self/clear_refs", "w") as fh:
    fh.write("5")
t0 = time.perf_counter()
run_refine_stage(Path(store), Path(out), cfg, resume=False)
print(json.dumps({"rss_before_kb": before, "peak_kb": status("VmHWM:"),
                  "seconds": time.perf_counter() - t0}))
"""


def _child(store: Path, out: Path, cfg: Path) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, str(store), str(out), str(cfg),
                          ";".join(OVERRIDES)], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    from endomd_batch.config import IngestSettings, load_config
    from endomd_batch.data.ingest import ingest_sequence
    from endomd_batch.data.synth import SynthSpec, generate_sequence
    from endomd_batch.job.slam_stage import run_slam_stage
    from endomd_batch.splat.ply import read_ply

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="200,1000")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "cpu.yaml")
    ap.add_argument("--work", type=Path, default=Path("/tmp/endomd-refine-memory"))
    args = ap.parse_args()
    rows = []
    for n in [int(x) for x in args.frames.split(",")]:
        name = f"mem_{n}"
        data, store, out = args.work / "data", args.work / f"{name}.h5", args.work / "out" / name
        if not (data / name).is_dir():
            generate_sequence(data, SynthSpec(name=name, frames=n, width=120, height=96, seed=5,
                                              flush_count=max(1, n // 150), flush_frames=6,
                                              drop_count=3, debris_count=1))
        ingest_sequence(data / name, store, IngestSettings(width_px=84, height_px=67))
        cfg = load_config(args.config, OVERRIDES)
        if not (out / "online" / "slam_run.json").is_file():
            t0 = time.perf_counter()
            run_slam_stage(store, out / "online", cfg)
            print(f"{name}: SLAM {time.perf_counter() - t0:.0f} s", flush=True)
        n_gauss = len(read_ply(out / "online" / "static_gaussians.ply").means)
        ref = _child(store, out, args.config)
        rows.append((n, n_gauss, ref["rss_before_kb"] / 1024, ref["peak_kb"] / 1024,
                     ref["seconds"]))
    table = Table(title="Hindsight pass: peak memory against the recording's length "
                        "(84×67 px, cpu.yaml, mapping.iterations=3)")
    for c in ("frames", "Gaussians (online)", "RSS before MB", "peak RSS during MB",
              "peak − before MB", "refine s"):
        table.add_column(c, justify="right")
    for n, g, b, r, s in rows:
        table.add_row(str(n), str(g), f"{b:.0f}", f"{r:.0f}", f"{r - b:.0f}", f"{s:.1f}")
    Console(width=160).print(table)
    print(f"(this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
