#!/usr/bin/env python
"""Temporal memory on vs off on a fixed synthetic degraded benchmark (issue 4's accuracy table).

Generates ≥ 4 sequences (150 frames at 337×270, processed at 168×135 — a quarter of the paper's
675×540 — each with 2 water-flush intervals plus drops and debris, fixed seeds; two of them with
the hard case: the camera travels 4–8 mm while blind), runs the SLAM with memory on and off, and
prints per sequence and on average: ATE RMSE (mm, SE(3) Umeyama on camera centres), the gate's
closure on flushed frames and openness on clean frames, frames to recover after each flush and
the pose error there, and s/frame of tracking and mapping.

    .venv/bin/python scripts/benchmark_memory.py [--frames 150] [--data DIR] [--set k=v ...]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: no spin-waiting on shared cores

import argparse
import csv
import tempfile
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from endomd_batch.config import IngestSettings, load_config
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.evaluate.trajectory import ate_rmse_mm, position_errors_mm
from endomd_batch.export.frames_csv import read_frames_csv
from endomd_batch.export.tum import read_tum
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.outputs_contract import SequenceOutputs

REPO = Path(__file__).resolve().parents[1]
SEQUENCES = [
    {"name": "bench_mem_0", "seed": 100},
    {"name": "bench_mem_1", "seed": 101, "drop_count": 6, "debris_count": 1},
    {"name": "bench_mem_2", "seed": 102, "flush_frames": 20, "flush_travel_mm": 6.0},
    {"name": "bench_mem_3", "seed": 103, "flush_frames": 20, "flush_travel_mm": 8.0,
     "debris_count": 3},
]


def flush_intervals(labels: list[int]) -> list[tuple[int, int]]:
    out, start = [], None
    for i, v in enumerate(labels + [0]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            out.append((start, i))
            start = None
    return out


def evaluate(out: Path, store: Path, labels: list[int]) -> dict:
    _, est = read_tum(SequenceOutputs(out).trajectory)
    with FrameStore(store) as s:
        gt = s.poses_gt
    rows = read_frames_csv(SequenceOutputs(out).frames_csv)
    gate = np.array([r.gate for r in rows], bool)
    flush = np.array(labels, bool)[: len(gate)]
    err = position_errors_mm(est, gt)
    recov, recov_err = [], []
    for _, b in flush_intervals(labels):
        after = [i for i in range(b, len(gate)) if gate[i]]
        if after:
            recov.append(after[0] - b)
            recov_err.append(float(err[after[0]]))
        else:
            recov.append(None)
            recov_err.append(None)
    return {
        "ate": ate_rmse_mm(est, gt),
        "closed_on_flush": float((~gate[flush]).mean()) if flush.any() else float("nan"),
        "open_on_clean": float(gate[~flush].mean()),
        "recover_frames": recov,
        "recover_err": recov_err,
        "track_s": float(np.mean([r.track_ms for r in rows]) / 1000),
        "map_s": float(np.mean([r.map_ms for r in rows]) / 1000),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "endomd_bench_memory")
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "cpu.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--only", action="append", default=None, help="sequence names to run")
    args = ap.parse_args()
    console = Console(width=200)
    results: dict[tuple[str, bool], dict] = {}
    specs = [s for s in SEQUENCES if args.only is None or s["name"] in args.only]
    for spec_kw in specs:
        name = spec_kw["name"]
        seq = args.data / name
        if not seq.is_dir():
            generate_sequence(args.data, SynthSpec(frames=args.frames, width=337, height=270,
                                                   flush_count=2, **spec_kw))
        store = args.data / f"{name}.h5"
        cfg0 = load_config(args.config, args.overrides)
        ingest_sequence(seq, store, IngestSettings(**{**cfg0.ingest.model_dump(),
                                                      "width_px": 168, "height_px": 135}))
        with open(args.data / "groundtruth" / name / "labels.csv") as fh:
            labels = [int(r["flush"]) for r in csv.DictReader(fh)]
        for memory in (True, False):
            cfg = load_config(args.config, args.overrides + [f"memory.enabled={str(memory).lower()}"])
            out = args.data / "out" / f"{name}_{'mem' if memory else 'nomem'}"
            run_slam_stage(store, out, cfg)
            results[(name, memory)] = r = evaluate(out, store, labels)
            console.print(f"{name} memory={'on' if memory else 'off'}: ATE {r['ate']:.2f} mm, "
                          f"recover {r['recover_frames']} err {r['recover_err']}")

    t = Table(title="temporal memory on vs off (168x135, synthetic degraded benchmark)")
    for c in ("sequence", "ATE on", "ATE off", "gate closed on flush", "gate open on clean",
              "frames to recover", "error at recovery (mm)", "track s/frame", "map s/frame"):
        t.add_column(c)
    names = [s["name"] for s in specs]
    for name in names:
        on, off = results[(name, True)], results[(name, False)]
        t.add_row(name, f"{on['ate']:.2f}", f"{off['ate']:.2f}", f"{on['closed_on_flush']:.2f}",
                  f"{on['open_on_clean']:.2f}", str(on["recover_frames"]),
                  str([None if e is None else round(e, 2) for e in on["recover_err"]]),
                  f"{on['track_s']:.3f}", f"{on['map_s']:.3f}")
    mean_on = np.mean([results[(n, True)]["ate"] for n in names])
    mean_off = np.mean([results[(n, False)]["ate"] for n in names])
    t.add_row("mean", f"{mean_on:.2f}", f"{mean_off:.2f}",
              f"{np.mean([results[(n, True)]['closed_on_flush'] for n in names]):.2f}",
              f"{np.mean([results[(n, True)]['open_on_clean'] for n in names]):.2f}", "", "",
              f"{np.mean([results[(n, True)]['track_s'] for n in names]):.3f}",
              f"{np.mean([results[(n, True)]['map_s'] for n in names]):.3f}")
    console.print(t)
    console.print(f"mean ATE with memory / without: {mean_on / mean_off:.1%}")


if __name__ == "__main__":
    main()
