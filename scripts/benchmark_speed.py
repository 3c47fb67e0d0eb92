#!/usr/bin/env python
"""Speed of the SLAM per frame — the paper's Table 3 columns: throughput (FPS), tracking time and
mapping time (s/frame) — at a given processed resolution and mapping iteration count, per device
and rasterizer backend. Also peak memory (process RSS; CUDA: peak allocated by torch), and, with
ground truth, the trajectory error (ATE RMSE) and static-vs-clean PSNR, so that backends can be
compared for speed and for equal results.

Each (device, backend, sequence) runs in a fresh child process over the same ingested frames, so
peak RSS is that run's. The per-frame times are the SLAM loop's own (frames.csv track_ms /
map_ms; the mapper synchronises CUDA before reading its timer); the first frame of each sequence
(initialisation, allocator warm-up) is left out of the means. On the CPU the default backends are
`torch` (the PyTorch reference) and `cpp` (the fused kernel, when it builds): the table gives
each cpp row's FPS relative to torch and its ATE / PSNR differences per sequence (max |Δ|).

    .venv/bin/python scripts/benchmark_speed.py [--width 168 --height 135] [--iterations 8]
        [--frames 30] [--devices cpu,cuda] [--backends torch,cpp] [--set k=v ...]
    .venv/bin/python scripts/benchmark_speed.py --demo      # the demo cohort's three sequences
                                                            # (manifests/demo.yaml), cpu.yaml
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

ROOT = Path(__file__).resolve().parents[1]


def child(args: argparse.Namespace) -> None:
    import torch

    from endomd_batch.config import load_config
    from endomd_batch.export.frames_csv import read_frames_csv
    from endomd_batch.job.slam_stage import run_slam_stage
    from endomd_batch.outputs_contract import SequenceOutputs

    overrides = [f"device={args.device}", *args.set, f"render.backend={args.backend}"]
    if args.iterations is not None:
        overrides.append(f"mapping.iterations={args.iterations}")
    cfg = load_config(args.config, overrides)
    out = Path(args.out)
    t0 = time.perf_counter()
    run_slam_stage(Path(args.store), out, cfg)
    wall = time.perf_counter() - t0
    rows = read_frames_csv(SequenceOutputs(out).frames_csv)[1:]  # first frame: initialisation, warm-up
    track = [r.track_ms / 1000 for r in rows]
    mapping = [r.map_ms / 1000 for r in rows]
    res = {
        "device": args.device, "backend": args.backend, "sequence": args.name,
        "frames": len(rows), "track_s_sum": sum(track), "map_s_sum": sum(mapping),
        "mapped_frames": sum(r.mapped for r in rows),
        "stage_wall_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_cuda_mb": (torch.cuda.max_memory_allocated() / 2**20
                         if args.device.startswith("cuda") else None),
        "torch_threads": torch.get_num_threads(),
        "ate_mm": None, "clean_psnr_db": None,
    }
    if args.gt:
        from endomd_batch.evaluate.sequence import evaluate_sequence

        m = evaluate_sequence(out, cfg, Path(args.gt), store_path=Path(args.store))
        res["ate_mm"] = m["trajectory"].get("ate_rmse_mm")
        svc = m["images"].get("static_vs_clean", {}) if m["images"].get("available", True) else {}
        res["clean_psnr_db"] = svc.get("psnr_db")
    print("RESULT " + json.dumps(res))


def _sequences(args, work: Path):
    """[(name, SynthSpec)]: the demo cohort's, or one benchmark sequence."""
    from endomd_batch.data.synth import SynthSpec

    if args.demo:
        import yaml

        man = yaml.safe_load((ROOT / "manifests" / "demo.yaml").read_text())
        return [(s["id"], SynthSpec(name=s["id"], **s.get("options", {})))
                for s in man["synthesize"]]
    # the synthetic source at about twice the processed width, in the C3VDv2 camera's 1.25 aspect
    src_w = 5 * max(4, round(2 * args.width / 5))
    return [("bench_speed", SynthSpec(name="bench_speed", frames=args.frames, width=src_w,
                                      height=src_w * 4 // 5, seed=7,
                                      flush_count=1 if args.frames >= 20 else 0,
                                      flush_frames=max(2, args.frames // 8)))]


def _aggregate(results: list[dict]) -> list[dict]:
    """Per (device, backend): summed frames and times over the sequences, and per-sequence
    ATE / PSNR."""
    groups: dict[tuple[str, str], dict] = {}
    for r in results:
        g = groups.setdefault((r["device"], r["backend"]), {
            "device": r["device"], "backend": r["backend"], "frames": 0, "track": 0.0,
            "map": 0.0, "mapped": 0, "peak_rss_mb": 0.0, "peak_cuda_mb": None,
            "threads": r["torch_threads"], "ate": {}, "psnr": {}})
        g["frames"] += r["frames"]
        g["track"] += r["track_s_sum"]
        g["map"] += r["map_s_sum"]
        g["mapped"] += r["mapped_frames"]
        g["peak_rss_mb"] = max(g["peak_rss_mb"], r["peak_rss_mb"])
        if r["peak_cuda_mb"] is not None:
            g["peak_cuda_mb"] = max(g["peak_cuda_mb"] or 0.0, r["peak_cuda_mb"])
        g["ate"][r["sequence"]] = r["ate_mm"]
        g["psnr"][r["sequence"]] = r["clean_psnr_db"]
    out = []
    for g in groups.values():
        n = max(g["frames"], 1)
        g.update(fps=g["frames"] / max(g["track"] + g["map"], 1e-9), tracking_s=g["track"] / n,
                 mapping_s=g["map"] / n)
        out.append(g)
    return out


def _max_diff(a: dict, b: dict) -> float | None:
    d = [abs(a[k] - b[k]) for k in a if a.get(k) is not None and b.get(k) is not None]
    return max(d) if d else None


def _mean(d: dict) -> float | None:
    v = [x for x in d.values() if x is not None]
    return sum(v) / len(v) if v else None


def print_table(rows: list[dict], title: str, gpu: str | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for col in ("device", "backend", "Throughput (FPS) ↑", "Tracking (s/frame) ↓",
                "Mapping (s/frame) ↓", "FPS vs torch", "mapped frames", "ATE RMSE (mm)",
                "max |ΔATE| (mm)", "static-vs-clean PSNR (dB)", "max |ΔPSNR| (dB)",
                "peak RSS (MB)", "peak CUDA (MB)", "threads"):
        t.add_column(col, justify="right")
    base = {r["device"]: r for r in rows if r["backend"] == "torch"}

    def f(v, fmt):
        return "—" if v is None else format(v, fmt)

    for r in rows:
        b = base.get(r["device"]) if r["backend"] != "torch" else None
        name = r["device"] + (f" ({gpu})" if r["device"].startswith("cuda") and gpu else "")
        t.add_row(name, r["backend"], f"{r['fps']:.2f}", f"{r['tracking_s']:.3f}",
                  f"{r['mapping_s']:.3f}", f(r["fps"] / b["fps"] if b else None, ".2f"),
                  f"{r['mapped']}/{r['frames']}", f(_mean(r["ate"]), ".4f"),
                  f(_max_diff(r["ate"], b["ate"]) if b else None, ".4f"),
                  f(_mean(r["psnr"]), ".2f"),
                  f(_max_diff(r["psnr"], b["psnr"]) if b else None, ".3f"),
                  f"{r['peak_rss_mb']:.0f}", f(r["peak_cuda_mb"], ".0f"), str(r["threads"]))
    Console(width=max(Console().width, 200)).print(t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=None, help="processed width (default 168)")
    ap.add_argument("--height", type=int, default=None, help="processed height (default 135)")
    ap.add_argument("--iterations", type=int, default=None,
                    help="mapping iterations per frame (default 8; --demo: the config's)")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--demo", action="store_true",
                    help="the demo cohort's sequences (manifests/demo.yaml) with configs/cpu.yaml")
    ap.add_argument("--devices", default=None, help="comma list (default: cpu, plus cuda if present)")
    ap.add_argument("--backends", default=None,
                    help="comma list of render.backend values (default: torch and cpp on the "
                    "CPU, auto on CUDA)")
    ap.add_argument("--config", default=None, help="config YAML (default: built-in paper "
                    "settings; --demo: configs/cpu.yaml)")
    ap.add_argument("--set", action="append", default=[], help="extra override k=v")
    ap.add_argument("--json", default=None, help="also write the per-device rows here (JSON)")
    ap.add_argument("--work", default=None, help="keep the runs in this folder (default: temp)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    ap.add_argument("--backend", default="auto", help=argparse.SUPPRESS)
    ap.add_argument("--store", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--name", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--gt", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.demo and args.config is None:
        args.config = str(ROOT / "configs" / "cpu.yaml")
    if not args.demo:
        args.width = args.width or 168
        args.height = args.height or 135
        args.iterations = args.iterations if args.iterations is not None else 8

    import torch

    from endomd_batch.config import load_config
    from endomd_batch.data.ingest import ingest_sequence
    from endomd_batch.data.synth import generate_sequence
    from endomd_batch.splat.raster_cpp import load_kernel

    devices = args.devices.split(",") if args.devices else (
        ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    size = [f"ingest.width_px={args.width}", f"ingest.height_px={args.height}"] if args.width \
        else []
    cfg = load_config(args.config, size + list(args.set))
    iters = args.iterations if args.iterations is not None else cfg.mapping.iterations
    tmp = tempfile.TemporaryDirectory(prefix="bench_speed_") if args.work is None else None
    work = Path(args.work) if args.work else Path(tmp.name)
    results = []
    try:
        seqs = _sequences(args, work)
        stores = []
        for name, spec in seqs:
            if not (work / "data" / name).is_dir():
                generate_sequence(work / "data", spec)
            store = work / f"{name}.h5"
            ingest_sequence(work / "data" / name, store, cfg.ingest, sequence_id=name)
            gt = work / "data" / "groundtruth" / name
            stores.append((name, store, gt if gt.is_dir() else None))
        for dev in devices:
            if args.backends:
                backends = args.backends.split(",")
            elif dev == "cpu":
                backends = ["torch"] + (["cpp"] if load_kernel() is not None else [])
            else:
                backends = ["auto"]
            for backend in backends:
                for name, store, gt in stores:
                    cmd = [sys.executable, __file__, "--child", "--device", dev, "--backend",
                           backend, "--store", str(store), "--name", name,
                           "--out", str(work / "out" / f"{dev}_{backend}" / name),
                           *size_args(args), *(["--gt", str(gt)] if gt else [])]
                    if args.config:
                        cmd += ["--config", args.config]
                    for s in args.set:
                        cmd += ["--set", s]
                    p = subprocess.run(cmd, capture_output=True, text=True)
                    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")),
                                None)
                    if p.returncode != 0 or line is None:
                        print(f"{dev}/{backend}/{name}: failed\n{p.stderr[-2000:]}",
                              file=sys.stderr)
                        continue
                    results.append(json.loads(line[7:]))
                    r = results[-1]
                    print(f"  {dev}/{backend}/{name}: {r['frames']} frames, "
                          f"{(r['track_s_sum'] + r['map_s_sum']) / max(r['frames'], 1):.3f} "
                          f"s/frame, ATE {r['ate_mm']}", file=sys.stderr, flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    rows = _aggregate(results)
    w, h = cfg.ingest.width_px, cfg.ingest.height_px
    what = (f"demo cohort ({len(seqs)} sequences, {sum(s.frames for _, s in seqs)} frames)"
            if args.demo else f"{args.frames} frames")
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    print_table(rows, f"SLAM speed at {w}×{h}, {iters} mapping iterations, {what} (first frame "
                      f"of each sequence excluded)", gpu)
    if args.json:
        Path(args.json).write_text(json.dumps({"gpu": gpu, "width": w, "height": h,
                                               "iterations": iters, "rows": rows}, indent=1))
    if len(results) < len(devices) * len(stores):
        sys.exit(1)


def size_args(args) -> list[str]:
    out = []
    if args.iterations is not None:
        out += ["--iterations", str(args.iterations)]
    if args.width:
        out += ["--set", f"ingest.width_px={args.width}", "--set", f"ingest.height_px={args.height}"]
    return out


if __name__ == "__main__":
    main()
