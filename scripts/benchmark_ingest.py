#!/usr/bin/env python
"""Ingest throughput against bare PNG+TIFF decoding of the same files, at native 1350×1080.

Generates a synthetic sequence at C3VD's native size once (cached under --data), then times
(a) bare decoding of every RGB PNG and depth TIFF with cv2.imdecode, single-threaded and with the
same thread count ingest uses, and (b) the full ingest (decode + undistort + compress + write)
to 675×540, each in a fresh process. With --baseline-src (a source tree of another commit, e.g.
`git archive <commit> endomd_batch | tar -x -C /tmp/base`) that commit's ingest is timed in the
same run, interleaved, and its store is compared with this tree's, dataset by dataset. Prints a table
of frames/s (best of the repeats) and CPU time per frame (all threads; least of the repeats: on a
shared machine the CPU figure is the steadier one); the target is ingest ≥ 0.7× bare decode.

    .venv/bin/python scripts/benchmark_ingest.py [--frames 60] [--repeats 3] [--baseline-src DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import h5py
import numpy as np
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]

# run in a fresh interpreter with PYTHONPATH = the source tree under test; prints frames/s
_INGEST = """
import sys
from pathlib import Path
from endomd_batch.config import IngestSettings
from endomd_batch.data.ingest import ingest_sequence
import time
s = IngestSettings(width_px=int(sys.argv[3]), height_px=int(sys.argv[4]), workers=int(sys.argv[5]))
c0 = time.process_time()
r = ingest_sequence(Path(sys.argv[1]), Path(sys.argv[2]), s, force=True)
print(r.n_frames / r.seconds, (time.process_time() - c0) / r.n_frames)
"""


def bare_decode(paths: list[tuple[Path, Path]], workers: int) -> tuple[float, float]:
    """(frames/s, CPU seconds per frame, all threads)."""
    def one(pair: tuple[Path, Path]) -> int:
        rgb = cv2.imdecode(np.frombuffer(pair[0].read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        dep = cv2.imdecode(np.frombuffer(pair[1].read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
        return rgb.shape[0] + dep.shape[0]

    t0, c0 = time.perf_counter(), time.process_time()
    if workers == 1:
        for p in paths:
            one(p)
    else:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(one, paths))
    return len(paths) / (time.perf_counter() - t0), (time.process_time() - c0) / len(paths)


def timed_ingest(src: Path, seq: Path, out: Path, width: int, height: int,
                 workers: int) -> tuple[float, float]:
    """(frames/s, CPU seconds per frame, all threads) of one ingest in a fresh process."""
    env = dict(os.environ, PYTHONPATH=str(src))
    r = subprocess.run([sys.executable, "-c", _INGEST, str(seq), str(out), str(width),
                        str(height), str(workers)], env=env, capture_output=True, text=True,
                       cwd=tempfile.gettempdir())
    if r.returncode != 0:
        raise SystemExit(f"ingest from {src} failed:\n{r.stderr}")
    fps, cpu = r.stdout.strip().splitlines()[-1].split()
    return float(fps), float(cpu)


def _raw_chunks_equal(da, db) -> bool:
    for i in range(da.shape[0]):
        off = (i,) + (0,) * (da.ndim - 1)
        if da.id.read_direct_chunk(off) != db.id.read_direct_chunk(off):
            return False
    return True


def store_differences(a: Path, b: Path) -> list[str]:
    """How the store `a` differs from `b`, dataset by dataset and in its attributes (one line
    each; a dataset equal to the last raw chunk says so)."""
    import hdf5plugin  # noqa: F401

    out = []
    with h5py.File(a) as fa, h5py.File(b) as fb:
        for k in sorted(set(fa) | set(fb)):
            if k not in fa or k not in fb or fa[k].shape != fb[k].shape:
                out.append(f"{k}: only in one store, or shapes differ")
                continue
            va, vb = fa[k][()], fb[k][()]
            if np.array_equal(va, vb):
                chunked = fa[k].chunks and fa[k].ndim >= 3
                same_bytes = not chunked or _raw_chunks_equal(fa[k], fb[k])
                out.append(f"{k}: identical" + ("" if same_bytes else " values, chunks differ"))
                continue
            n = np.count_nonzero(va != vb)
            line = f"{k}: {n} of {va.size} values differ"
            if va.dtype.kind == "f":
                d = np.abs(va.astype(float) - vb)
                line += f", |Δ| mean {d.mean():.2g}, max {d.max():.3g}"
            out.append(line)
        keys = set(fa.attrs) | set(fb.attrs)
        differ = sorted(k for k in keys if k not in fa.attrs or k not in fb.attrs
                        or not np.array_equal(fa.attrs[k], fb.attrs[k]))
        out.append("attributes: " + (f"differ: {', '.join(differ)}" if differ else "identical"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3, help="best of N timings")
    ap.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "endomd_bench_ingest")
    ap.add_argument("--width", type=int, default=675)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--baseline-src", type=Path, default=None,
                    help="a source tree (holding endomd_batch/) of the commit to compare with")
    args = ap.parse_args()
    from endomd_batch.data.c3vd import discover_sequence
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
    trees = {"this tree": REPO}
    if args.baseline_src is not None:
        trees["baseline"] = args.baseline_src.resolve()
    # warm the page cache so that both measure decoding, not the disk
    for a, b in pairs:
        a.read_bytes(), b.read_bytes()
    # best frames/s and least CPU per frame over the repeats; the CPU figure is the one that
    # holds on a shared machine (what the frames/s would be with the cores to itself)
    best = {k: 0.0 for k in ("bare1", "bareN", *trees)}
    cpu = {k: float("inf") for k in best}

    def keep(key: str, fps_cpu: tuple[float, float]) -> None:
        best[key] = max(best[key], fps_cpu[0])
        cpu[key] = min(cpu[key], fps_cpu[1])

    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            keep("bare1", bare_decode(pairs, 1))
            keep("bareN", bare_decode(pairs, workers))
            for key, src in trees.items():
                keep(key, timed_ingest(src, seq, Path(tmp) / f"{key}.h5", args.width,
                                       args.height, workers))
        size_mb = (Path(tmp) / "this tree.h5").stat().st_size / 1e6
        differences = (store_differences(Path(tmp) / "this tree.h5", Path(tmp) / "baseline.h5")
                       if "baseline" in trees else None)
    t = Table(title=f"ingest 1350x1080 → {args.width}x{args.height}, {len(pairs)} frames, "
                    f"{workers} threads (best of {args.repeats})")
    for c in ("measure", "frames/s", "× bare decode (same threads)", "CPU ms/frame",
              "× bare decode (CPU)"):
        t.add_column(c)
    ms = {k: 1e3 * v for k, v in cpu.items()}
    t.add_row("bare PNG+TIFF decode, 1 thread", f"{best['bare1']:.1f}", "", f"{ms['bare1']:.1f}",
              "")
    t.add_row(f"bare PNG+TIFF decode, {workers} threads", f"{best['bareN']:.1f}", "1.00",
              f"{ms['bareN']:.1f}", "1.00")
    for key, src in trees.items():
        label = f"ingest, {key}" + (f" ({src})" if key == "baseline" else "")
        t.add_row(label, f"{best[key]:.1f}", f"{best[key] / best['bareN']:.2f}",
                  f"{ms[key]:.1f}", f"{ms['bareN'] / ms[key]:.2f}")
    Console(width=200).print(t)
    print(f"store size: {size_mb:.1f} MB ({size_mb / len(pairs):.2f} MB/frame)")
    if differences is not None:
        print("this tree's store against the baseline's:")
        for line in differences:
            print(f"  {line}")


if __name__ == "__main__":
    main()
