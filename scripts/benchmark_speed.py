#!/usr/bin/env python
"""Speed of the SLAM per frame — the paper's Table 3 columns: throughput (FPS), tracking time and
mapping time (s/frame) — at a given processed resolution and mapping iteration count, on the CPU
and, when present, the GPU. Also peak memory (process RSS; CUDA: peak allocated by torch).

Each device runs in a fresh child process over the same synthetic degraded sequence (generated
and ingested once), so peak RSS is that run's. The per-frame times are the SLAM loop's own
(frames.csv track_ms / map_ms; the mapper synchronises CUDA before reading its timer); the first
frame (initialisation, allocator warm-up) is left out of the means.

    .venv/bin/python scripts/benchmark_speed.py [--width 168 --height 135] [--iterations 8]
        [--frames 30] [--devices cpu,cuda] [--set k=v ...]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: no spin-waiting on shared cores

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(args: argparse.Namespace) -> None:
    import torch

    from endomd_batch.batch.slam_stage import run_slam_stage
    from endomd_batch.config import load_config
    from endomd_batch.export.frames_csv import read_frames_csv

    overrides = [f"device={args.device}", f"mapping.iterations={args.iterations}",
                 f"ingest.width_px={args.width}", f"ingest.height_px={args.height}",
                 *args.set]
    if args.device == "cpu":
        overrides.append("render.backend=torch")
    cfg = load_config(args.config, overrides)
    out = Path(args.work) / f"out_{args.device}"
    t0 = time.perf_counter()
    run_slam_stage(Path(args.store), out, cfg)
    wall = time.perf_counter() - t0
    rows = read_frames_csv(out / "frames.csv")[1:]  # first frame: initialisation, warm-up
    track = [float(r["track_ms"]) / 1000 for r in rows]
    mapping = [float(r["map_ms"]) / 1000 for r in rows]
    n = len(rows)
    res = {
        "device": args.device,
        "frames": n,
        "tracking_s": sum(track) / n,
        "mapping_s": sum(mapping) / n,
        "mapped_frames": sum(r["mapped"] == "1" for r in rows),
        "fps": n / (sum(track) + sum(mapping)),
        "stage_wall_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_cuda_mb": (torch.cuda.max_memory_allocated() / 2**20
                         if args.device.startswith("cuda") else None),
        "torch_threads": torch.get_num_threads(),
    }
    print("RESULT " + json.dumps(res))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=168)
    ap.add_argument("--height", type=int, default=135)
    ap.add_argument("--iterations", type=int, default=8, help="mapping iterations per frame")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--devices", default=None, help="comma list (default: cpu, plus cuda if present)")
    ap.add_argument("--config", default=None, help="config YAML (default: built-in paper settings)")
    ap.add_argument("--set", action="append", default=[], help="extra override k=v")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    ap.add_argument("--store", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--work", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    import torch
    from rich.console import Console
    from rich.table import Table

    from endomd_batch.config import IngestSettings
    from endomd_batch.data.ingest import ingest_sequence
    from endomd_batch.data.synth import SynthSpec, generate_sequence

    devices = args.devices.split(",") if args.devices else (
        ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    # the synthetic source at about twice the processed width, in the C3VDv2 camera's 1.25 aspect
    src_w = 5 * max(4, round(2 * args.width / 5))
    src_h = src_w * 4 // 5
    with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmp:
        work = Path(tmp)
        generate_sequence(work / "data", SynthSpec(name="bench_speed", frames=args.frames,
                                                   width=src_w, height=src_h, seed=7,
                                                   flush_count=1 if args.frames >= 20 else 0,
                                                   flush_frames=max(2, args.frames // 8)))
        store = work / "frames.h5"
        ingest_sequence(work / "data" / "bench_speed", store,
                        IngestSettings(width_px=args.width, height_px=args.height))
        results = []
        for dev in devices:
            cmd = [sys.executable, __file__, "--child", "--device", dev, "--store", str(store),
                   "--work", str(work), "--width", str(args.width), "--height", str(args.height),
                   "--iterations", str(args.iterations)]
            if args.config:
                cmd += ["--config", args.config]
            for s in args.set:
                cmd += ["--set", s]
            p = subprocess.run(cmd, capture_output=True, text=True)
            line = next((ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if p.returncode != 0 or line is None:
                print(f"{dev}: failed\n{p.stderr[-2000:]}", file=sys.stderr)
                continue
            results.append(json.loads(line[7:]))
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    t = Table(title=f"SLAM speed at {args.width}×{args.height}, {args.iterations} mapping "
                    f"iterations, {args.frames} frames (first frame excluded)")
    for col in ("device", "Throughput (FPS) ↑", "Tracking (s/frame) ↓", "Mapping (s/frame) ↓",
                "mapped frames", "peak RSS (MB)", "peak CUDA (MB)", "threads"):
        t.add_column(col, justify="right")
    for r in results:
        name = r["device"] + (f" ({gpu})" if r["device"].startswith("cuda") and gpu else "")
        t.add_row(name, f"{r['fps']:.2f}", f"{r['tracking_s']:.3f}", f"{r['mapping_s']:.3f}",
                  f"{r['mapped_frames']}/{r['frames']}", f"{r['peak_rss_mb']:.0f}",
                  "—" if r["peak_cuda_mb"] is None else f"{r['peak_cuda_mb']:.0f}",
                  str(r["torch_threads"]))
    Console(width=max(Console().width, 120)).print(t)
    if len(results) < len(devices):
        sys.exit(1)


if __name__ == "__main__":
    main()
