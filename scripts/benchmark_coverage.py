"""Coverage against the generator's ground truth (issue 22), on sequences that hide wall:
folds (every sequence), a retreat that re-views a segment, a long flush the camera advances
through, and lens artefacts. Each is processed by `endomd-batch process` (cpu.yaml: the whole
pipeline, hindsight pass included); the table compares metrics.json's `coverage` with the
clear-lens truth (frames outside flushes, pixels not behind a drop or debris).

  fraction        the tool's observed share of the modelled wall over the explored length
  true            the same share of the true colon mesh (faces hit by a clear primary ray)
  IoU             of the blind cells on the unrolled grid
  recall          of true holes ≥ 10 mm² (found: a listed hole overlaps it)
  false/100mm     listed holes ≥ 10 mm² that overlap no true blind cell, per 100 mm explored
  seen-blind      share of the true blind cells (past the first 15 mm) the tool calls seen:
                  a fold's far side called seen because its near side was shows up here
  cov/slam        the coverage stage's time over the SLAM's (CPU)

    .venv/bin/python scripts/benchmark_coverage.py [--seeds 410,411,412,413] [--frames 300]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from endomd_batch.coverage.compute import compute_coverage, recorded_grid  # noqa: E402
from endomd_batch.data.framestore import FrameStore  # noqa: E402
from endomd_batch.evaluate.coverage import (  # noqa: E402
    coverage_metrics,
    truly_blind,
    truth_on_grid,
)
from endomd_batch.evaluate.sequence import run_config  # noqa: E402

START_MM = 15.0


def kinds(frames: int) -> list[tuple[str, dict]]:
    base = {"frames": frames, "width": 337, "height": 270, "fold_depth_mm": 5.0,
            "drop_count": 2, "debris_count": 1}
    return [
        ("folds", {**base, "flush_count": 1, "flush_frames": 8}),
        ("retreat", {**base, "flush_count": 1, "flush_frames": 8, "retreat_mm": 20.0,
                     "retreat_at": 0.55}),
        ("long_flush", {**base, "flush_count": 1, "flush_frames": 60,
                        "flush_travel_mm": 15.0}),
        ("lens", {**base, "flush_count": 2, "flush_frames": 10, "drop_count": 5,
                  "debris_count": 3, "refracting_drop_count": 2}),
    ]


def seen_blind(out: Path, gt: Path, map_from_world: np.ndarray) -> float | None:
    """Share of the true blind cells past the first START_MM that the tool calls seen."""
    doc = json.loads((out / "coverage.json").read_text())
    grid = recorded_grid(doc)
    observed = grid.observed
    blind = truly_blind(*truth_on_grid(doc, gt, map_from_world)[:2]) \
        & (grid.s[:, None] > grid.s[0] + START_MM)
    return float(observed[blind].mean()) if blind.any() else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="410,411,412,413")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--work", type=Path, default=ROOT / "outputs" / "benchmark_coverage")
    ap.add_argument("--table-only", action="store_true",
                    help="do not run process (the outputs are there): recompute and compare")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    work = args.work.resolve()
    entries = []
    for seed, (kind, opts) in zip(seeds, kinds(args.frames) * 4):
        entries.append({"id": f"{kind}_{seed}", "options": {**opts, "seed": seed}})
    manifest = {"cohort": "coverage", "dataset_root": str(work / "data"),
                "output_root": str(work / "out"), "config": str(ROOT / "configs" / "cpu.yaml"),
                "synthesize": entries, "sequences": [{"id": e["id"]} for e in entries]}
    work.mkdir(parents=True, exist_ok=True)
    (work / "manifest.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    rc = 0
    if not args.table_only:
        t0 = time.perf_counter()
        env = dict(os.environ, COLUMNS="200")
        res = subprocess.run([sys.executable, "-m", "endomd_batch", "process",
                              str(work / "manifest.yaml")], capture_output=True, text=True,
                             env=env)
        rc = res.returncode
        print(f"process: rc {rc} in {time.perf_counter() - t0:.0f} s")
        if rc != 0:
            print(res.stdout[-3000:], res.stderr[-3000:])
    head = (f"{'sequence':<16}{'explored':>9}{'fraction':>9}{'true':>7}{'error':>8}{'IoU':>6}"
            f"{'holes':>7}{'found':>6}{'recall':>7}{'false/100mm':>12}{'seen-blind':>11}"
            f"{'cov s':>7}{'cov/slam':>9}")
    print(head)
    print("-" * len(head))
    for e in entries:
        out = work / "out" / e["id"]
        gt = work / "data" / "groundtruth" / e["id"] / "coverage_clear_mesh.obj"
        try:
            metrics = json.loads((out / "metrics.json").read_text())
            slam_s = json.loads((out / "online" / "slam_run.json").read_text())["seconds"]
            align = np.asarray(metrics["trajectory"]["alignment_gt_from_est"])
        except (OSError, KeyError, ValueError, TypeError) as exc:
            print(f"{e['id']:<16} unavailable ({exc})")
            continue
        # the stage again, timed here (its outputs carry no run time; same inputs, same bytes),
        # and its comparison with the truth, so a changed coverage code needs no SLAM rerun
        t1 = time.perf_counter()
        compute_coverage(out, out / "frames.h5", run_config(out).coverage)
        cov_s = time.perf_counter() - t1
        with FrameStore(out / "frames.h5") as store:
            map_from_world = np.linalg.inv(store.poses_gt[0] @ align)
        m = coverage_metrics(out / "coverage.json", [("clear_lens", gt)], map_from_world)
        v = m["vs_clear_lens"]
        sb = seen_blind(out, gt, map_from_world)
        recall = "n/a" if v["hole_recall"] is None else f"{v['hole_recall']:.2f}"
        print(f"{e['id']:<16}{m['explored_length_mm']:>9.1f}{m['fraction']:>9.3f}"
              f"{v['fraction_true']:>7.3f}{v['fraction_error']:>+8.3f}{v['blind_iou']:>6.2f}"
              f"{v['true_holes']:>7d}{v['holes_found']:>6d}{recall:>7}"
              f"{v['false_holes_per_100mm']:>12.2f}"
              f"{'n/a' if sb is None else f'{sb:.3f}':>11}{cov_s:>7.1f}{cov_s / slam_s:>9.3f}")
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
