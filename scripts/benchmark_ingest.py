#!/usr/bin/env python
"""Ingest throughput against bare PNG+TIFF decoding of the same files, at native 1350×1080.

Generates a synthetic sequence at C3VD's native size once (cached under --data), then times
(a) bare decoding of every RGB PNG and depth TIFF with cv2.imdecode, single-threaded and with the
same thread count ingest uses, and (b) the full ingest (decode + undistort + compress + write)
to 675×540. Prints a table; the target is ingest ≥ 0.7× bare decode.

    .venv/bin/python scripts/benchmark_ingest.py [--frames 60] [--repeats 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from endomd_batch.config import IngestSettings
from endomd_batch.data.c3vd import discover_sequence
from endomd_batch.data.ingest import ingest_sequence


def bare_decode(paths: list[tuple[Path, Path]], workers: int) -> float:
    def one(pair: tuple[Path, Path]) -> int:
        rgb = cv2.imdecode(np.frombuffer(pair[0].read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        dep = cv2.imdecode(np.frombuffer(pair[1].read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
        return rgb.shape[0] + dep.shape[0]

    t0 = time.perf_counter()
    if workers == 1:
        for p in paths:
            one(p)
    else:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(one, paths))
    return len(paths) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=2, help="best of N timings")
    ap.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "endomd_bench_ingest")
    ap.add_argument("--width", type=int, default=675)
    ap.add_argument("--height", type=int, default=540)
    args = ap.parse_args()
    from endomd_batch.data.synth import SynthSpec, generate_sequence

    name = f"native_{args.frames}"
    seq = args.data / name
    if not seq.is_dir():
        t0 = time.perf_counter()
        generate_sequence(args.data, SynthSpec(name=name, frames=args.frames, width=1350,
                                               height=1080, seed=7, flush_count=1, flush_frames=5))
        print(f"generated {args.frames} frames at 1350x1080 in {time.perf_counter() - t0:.1f} s")
    files = discover_sequence(seq)
    pairs = [(files.rgb[i], files.depth[i]) for i in files.frame_ids]
    workers = os.cpu_count() or 1
    settings = IngestSettings(width_px=args.width, height_px=args.height)
    # warm the page cache so that both measure decoding, not the disk
    for a, b in pairs:
        a.read_bytes(), b.read_bytes()
    best = {"bare1": 0.0, "bareN": 0.0, "ingest": 0.0}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            best["bare1"] = max(best["bare1"], bare_decode(pairs, 1))
            best["bareN"] = max(best["bareN"], bare_decode(pairs, workers))
            r = ingest_sequence(seq, Path(tmp) / "s.h5", settings, force=True)
            best["ingest"] = max(best["ingest"], r.n_frames / r.seconds)
        size_mb = (Path(tmp) / "s.h5").stat().st_size / 1e6
    t = Table(title=f"ingest 1350x1080 → {args.width}x{args.height}, {len(pairs)} frames, "
                    f"{workers} cores (best of {args.repeats})")
    for c in ("measure", "frames/s", "× bare decode (same threads)"):
        t.add_column(c)
    t.add_row("bare PNG+TIFF decode, 1 thread", f"{best['bare1']:.1f}", "")
    t.add_row(f"bare PNG+TIFF decode, {workers} threads", f"{best['bareN']:.1f}", "1.00")
    t.add_row(f"ingest ({workers} threads)", f"{best['ingest']:.1f}",
              f"{best['ingest'] / best['bareN']:.2f}")
    Console(width=200).print(t)
    print(f"store size: {size_mb:.1f} MB ({size_mb / len(pairs):.2f} MB/frame)")


if __name__ == "__main__":
    main()
