"""The paper's Table 2 on synthetic degraded sequences: memory × decomposition (× lens evidence).

For each of ≥ 4 generated sequences (drops, debris, flushes; ground truth beside them) — plus, with
`--clean-control`, one with a clean lens (flushes only: every pixel called lens is a false
positive) — and each run configuration, runs the SLAM stage and the evaluation, and prints per
configuration (means over sequences) and per sequence:

  PSNR/SSIM composite vs observed frame (the paper's protocol), PSNR/SSIM static render vs the
  clean frame without lens artefacts (what a surgeon looks at), depth RMSE (mm), ATE (mm),
  transient-mask IoU on non-flush frames, and floaters: the share of static Gaussians farther than
  2 mm from the true surface (the synthetic colon mesh), after mapping the map's frame onto the
  ground truth's by the first camera (both trajectories start at their first pose).

  With `--lens`: the lens-evidence rows (decomposition on and off, memory on), and per run the
  mask F1, the average precision of the soft evidence (EXR channel `lens`), mask IoU by frames
  since an artefact's onset, static-vs-clean PSNR inside and outside the ground-truth masks, the
  share of pixels called lens, and SLAM seconds per frame.

    .venv/bin/python scripts/benchmark_ablation.py --sequences 4 --frames 60
    .venv/bin/python scripts/benchmark_ablation.py --lens --clean-control --sequences 4 --frames 60

With `--refine`: the hindsight pass against its clean-lens ceiling (scripts/benchmark_refine.py,
whose options it takes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import torch
from rich.console import Console
from rich.table import Table

from endomd_batch.config import load_config
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.evaluate.groundtruth import load_groundtruth
from endomd_batch.evaluate.renders import StaticRenderer
from endomd_batch.evaluate.sequence import evaluate_sequence
from endomd_batch.export.exr import mask_name, read_exr_channels
from endomd_batch.export.tum import read_tum
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.splat.ply import read_ply

ROOT = Path(__file__).resolve().parents[1]
# name → (memory, decomposition, lens evidence)
RUNS = {"m0d0": (False, False, False), "m1d0": (True, False, False),
        "m0d1": (False, True, False), "m1d1": (True, True, False),
        "m1d0L": (True, False, True), "m1d1L": (True, True, True)}
TABLE2 = ["m0d0", "m1d0", "m0d1", "m1d1"]
LENS_RUNS = ["m1d0", "m1d1", "m1d0L", "m1d1L"]
AGE_BINS = [(0, 1), (2, 3), (4, 8), (9, 16), (17, 32), (33, 10**9)]


def floaters(out_dir: Path, store: FrameStore, mesh_path: Path, far_mm: float = 2.0) -> float | None:
    """Share of static Gaussians farther than `far_mm` from the true surface."""
    if store.poses_gt is None:
        return None
    means = read_ply(SequenceOutputs(out_dir).static_ply).means.detach().cpu().numpy().astype(np.float64)
    if len(means) == 0:
        return None
    _, est = read_tum(SequenceOutputs(out_dir).trajectory)
    to_world = store.poses_gt[0] @ np.linalg.inv(est[0])  # first camera ↔ first camera
    pts = means @ to_world[:3, :3].T + to_world[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(mesh_path)))
    scene.add_triangles(mesh)
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    return float(np.mean(d > far_mm))


def average_precision(scores: np.ndarray, truth: np.ndarray) -> float | None:
    """Area under the precision–recall curve of soft scores (step-wise, as sklearn's AP)."""
    if not truth.any():
        return None
    order = np.argsort(-scores, kind="stable")
    t = truth[order]
    tp = np.cumsum(t)
    precision = tp / np.arange(1, len(t) + 1)
    return float(np.sum(precision[t]) / t.sum())


def mask_study(out_dir: Path, store: FrameStore, gt_dir: Path, cfg) -> dict:
    """Soft-evidence AP, IoU by frames since onset, PSNR inside/outside the true masks, share of
    pixels called lens — on non-flush frames (every frame for the masks, every 3rd for PSNR)."""
    gt = load_groundtruth(gt_dir, store)
    flush = lambda i: gt.labels.get(i, {}).get("flush", 0.0) > 0.5  # noqa: E731
    _, P = read_tum(SequenceOutputs(out_dir).trajectory)
    renderer = StaticRenderer(SequenceOutputs(out_dir).static_ply, store.K, store.width,
                              store.height, cfg)
    age = np.zeros((store.height, store.width), np.int64)
    bins = {b: [0, 0, 0] for b in AGE_BINS}  # tp, fn, fp
    soft, truth_all = [], []
    called, sq = [], {"in": [0.0, 0], "out": [0.0, 0]}
    for pos, i in enumerate(store.frame_index):
        i = int(i)
        truth = gt.transient(i)
        age = np.where(truth, age + 1, 0)
        if flush(i):
            continue
        exr = SequenceOutputs(out_dir).masks / mask_name(i)
        ch = read_exr_channels(exr) if exr.is_file() else {}
        if "Y" in ch:
            pred = ch["Y"] >= 0.5
            if "lens" in ch:
                soft.append(ch["lens"][::2, ::2].ravel())
                truth_all.append(truth[::2, ::2].ravel())
            called.append(float(pred.mean()))
            if truth.any():
                # false positives count toward the age of the nearest true pixel
                _, lab = cv2.distanceTransformWithLabels((~truth).astype(np.uint8), cv2.DIST_L2,
                                                         3, labelType=cv2.DIST_LABEL_PIXEL)
                vv, uu = np.nonzero(truth)
                lab_age = np.zeros(lab.max() + 1, np.int64)
                lab_age[lab[vv, uu]] = age[vv, uu]
                near_age = lab_age[lab]
                for (lo, hi), c in bins.items():
                    inb = (near_age >= lo) & (near_age <= hi)
                    c[0] += int((pred & truth & inb).sum())
                    c[1] += int((~pred & truth & inb).sum())
                    c[2] += int((pred & ~truth & inb).sum())
        if pos % 3 == 0:
            clean = gt.clean(i).astype(np.float32) / 255.0
            r = renderer(P[pos])
            e = ((np.clip(r.rgb, 0, 1) - clean) ** 2).sum(-1)
            for k, m in (("in", truth), ("out", ~truth)):
                sq[k][0] += float(e[m].sum())
                sq[k][1] += 3 * int(m.sum())
    psnr_of = lambda a: 10 * np.log10(a[1] / a[0]) if a[1] and a[0] > 0 else None  # noqa: E731
    return {
        "ap": average_precision(np.concatenate(soft), np.concatenate(truth_all)) if soft else None,
        "iou_by_age": {f"{lo}-{hi if hi < 10**9 else ''}": (c[0] / (c[0] + c[1] + c[2])
                                                            if c[0] + c[1] + c[2] else None)
                       for (lo, hi), c in bins.items()},
        "iou_first8": (lambda c: c[0] / max(c[0] + c[1] + c[2], 1))(
            [sum(bins[b][k] for b in AGE_BINS[:3]) for k in range(3)]),
        "psnr_in": psnr_of(sq["in"]), "psnr_out": psnr_of(sq["out"]),
        "called": float(np.mean(called)) if called else None,
    }


def main() -> int:
    if "--refine" in sys.argv[1:]:  # the hindsight pass vs its clean-lens ceiling
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from benchmark_refine import main as refine_main

        return refine_main([a for a in sys.argv[1:] if a != "--refine"])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=100, help="seed of the first sequence")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "cpu.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="extra config override section.key=value (all runs)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/endomd-ablation"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    ap.add_argument("--depth-corruption", action="store_true",
                    help="generate the sequences with lens artefacts in the depth too (debris "
                    "on the lens, drops at the refracted depth): the case that makes floaters")
    ap.add_argument("--lens", action="store_true",
                    help="the lens-evidence study (runs m1d0, m1d1, m1d0L, m1d1L) instead of "
                    "Table 2's four")
    ap.add_argument("--runs", default=None, help="comma-separated run names (of " +
                    ", ".join(RUNS) + ")")
    ap.add_argument("--clean-control", action="store_true",
                    help="add a sequence with a clean lens (flushes only)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = args.work / "data"
    console = Console(width=240)
    runs = args.runs.split(",") if args.runs else (LENS_RUNS if args.lens else TABLE2)
    seqs = [(f"abl_{args.seed + s:03d}", args.seed + s, False) for s in range(args.sequences)]
    if args.clean_control:
        seqs.append((f"clean_{args.seed + 100:03d}", args.seed + 100, True))
    rows: dict[str, list[dict]] = {r: [] for r in runs}
    t_start = time.perf_counter()
    for name, seed, clean_lens in seqs:
        s = seed - 100  # the artefact counts vary with the seed as before (seeds 100, 101, …)
        if not (data / name).is_dir():
            spec = SynthSpec(name=name, frames=args.frames, seed=seed, flush_count=1,
                             flush_frames=max(4, args.frames // 10),
                             drop_count=0 if clean_lens else 4 + s % 3,
                             debris_count=0 if clean_lens else 2 + s % 2,
                             depth_corruption=args.depth_corruption)
            generate_sequence(data, spec)
        base = load_config(args.config, list(args.overrides))
        store_path = args.work / f"{name}.h5"
        ingest_sequence(data / name, store_path, base.ingest, sequence_id=name)
        gt_dir = data / "groundtruth" / name
        for run in runs:
            memory, decomposition, lens = RUNS[run]
            cfg = load_config(args.config, list(args.overrides) + [
                f"memory.enabled={str(memory).lower()}",
                f"decomposition.enabled={str(decomposition).lower()}",
                f"decomposition.lens_evidence.enabled={str(lens).lower()}"])
            out = args.work / "out" / run / name
            t0 = time.perf_counter()
            res = run_slam_stage(store_path, out, cfg)
            seconds = time.perf_counter() - t0
            m = evaluate_sequence(out, cfg, gt_dir, store_path=store_path)
            with FrameStore(store_path) as store:
                fl = floaters(out, store, gt_dir / "mesh.ply")
                study = mask_study(out, store, gt_dir, cfg) if args.lens else {}
            img, tm = m["images"], m["transient_masks"]
            nf = tm.get("no_flush", {}) if tm.get("available") else {}
            row = {
                "sequence": name, "clean_lens": clean_lens, "seconds": seconds,
                "s_per_frame": seconds / max(res.n_frames, 1),
                "psnr": img["composite_vs_observed"]["psnr_db"],
                "ssim": img["composite_vs_observed"]["ssim"],
                "clean_psnr": img["static_vs_clean"].get("psnr_db"),
                "clean_ssim": img["static_vs_clean"].get("ssim"),
                "depth_rmse": img["depth_rmse_mm"],
                "ate": m["trajectory"].get("ate_rmse_mm"),
                "iou": None if clean_lens else nf.get("iou"),
                "f1": None if clean_lens else nf.get("f1"),
                "floaters": fl,
                **{k: v for k, v in study.items() if k != "iou_by_age"},
                **{f"iou_age_{k}": v for k, v in study.get("iou_by_age", {}).items()},
            }
            if clean_lens:
                row.update(ap=None, iou_first8=None,
                           **{k: None for k in row if k.startswith("iou_age_")})
            rows[run].append(row)
            console.print(f"{name} {run}: " + ", ".join(
                f"{k}={v:.3f}" for k, v in row.items() if isinstance(v, float)))
    depth = ", lens artefacts in the depth" if args.depth_corruption else ""
    cols = [("psnr", "PSNR dB"), ("ssim", "SSIM"), ("clean_psnr", "static-vs-clean PSNR"),
            ("clean_ssim", "static-vs-clean SSIM"), ("depth_rmse", "depth RMSE mm"),
            ("ate", "ATE mm"), ("iou", "mask IoU (no flush)"), ("floaters", "floaters >2 mm"),
            ("s_per_frame", "s/frame")]
    if args.lens:
        cols[7:7] = [("f1", "F1"), ("ap", "AP soft"), ("iou_first8", "IoU ≤8 frames"),
                     ("psnr_in", "PSNR in masks"), ("psnr_out", "PSNR out"),
                     ("called", "called lens")]

    def mean(run, k, clean_lens):
        vals = [r[k] for r in rows[run] if r[k] is not None and r["clean_lens"] == clean_lens]
        return f"{np.mean(vals):.3f}" if vals else "—"

    for clean_lens in ([False, True] if args.clean_control else [False]):
        what = "clean-lens control" if clean_lens else f"{args.sequences} degraded sequences"
        table = Table(title=f"Ablation: {what} × {args.frames} frames{depth}, "
                            f"{args.config.name}, means over sequences")
        table.add_column("run")
        for _, title in cols:
            table.add_column(title, justify="right")
        for run in runs:
            table.add_row(run, *[mean(run, k, clean_lens) for k, _ in cols])
        console.print(table)
    if args.lens:
        per = Table(title="Per sequence")
        for c in ["sequence", "run", "clean_psnr", "psnr_in", "psnr_out", "iou", "iou_first8",
                  "ap", "called", "ate", "floaters"]:
            per.add_column(c)
        for run in runs:
            for r in rows[run]:
                per.add_row(r["sequence"], run, *[
                    "—" if r.get(k) is None else f"{r[k]:.3f}"
                    for k in ["clean_psnr", "psnr_in", "psnr_out", "iou", "iou_first8", "ap",
                              "called", "ate", "floaters"]])
        console.print(per)
        ages = Table(title="Mask IoU by frames since an artefact's onset (degraded sequences)")
        ages.add_column("run")
        age_keys = [k for k in rows[runs[0]][0] if k.startswith("iou_age_")]
        for k in age_keys:
            ages.add_column(k.removeprefix("iou_age_"), justify="right")
        for run in runs:
            ages.add_row(run, *[mean(run, k, False) for k in age_keys])
        console.print(ages)
    console.print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
