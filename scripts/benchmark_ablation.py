"""The paper's Table 2 on synthetic degraded sequences: memory × decomposition.

For each of ≥ 4 generated sequences (drops, debris, flushes; ground truth beside them) and each of
the four combinations, runs the SLAM stage and the evaluation, and prints per combination (means
over sequences):

  PSNR/SSIM composite vs observed frame (the paper's protocol), PSNR/SSIM static render vs the
  clean frame without lens artefacts (what a surgeon looks at), depth RMSE (mm), ATE (mm),
  transient-mask IoU on non-flush frames, and floaters: the share of static Gaussians farther than
  2 mm from the true surface (the synthetic colon mesh), after mapping the map's frame onto the
  ground truth's by the first camera (both trajectories start at their first pose).

    .venv/bin/python scripts/benchmark_ablation.py --sequences 4 --frames 60
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
from rich.console import Console
from rich.table import Table

from endomd_batch.batch.slam_stage import run_slam_stage
from endomd_batch.config import load_config
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.evaluate.sequence import evaluate_sequence
from endomd_batch.export.tum import read_tum
from endomd_batch.splat.ply import read_ply

ROOT = Path(__file__).resolve().parents[1]
COMBOS = [(False, False), (True, False), (False, True), (True, True)]  # (memory, decomposition)


def floaters(out_dir: Path, store: FrameStore, mesh_path: Path, far_mm: float = 2.0) -> float | None:
    """Share of static Gaussians farther than `far_mm` from the true surface."""
    if store.poses_gt is None:
        return None
    means = read_ply(out_dir / "static_gaussians.ply").means.detach().cpu().numpy().astype(np.float64)
    if len(means) == 0:
        return None
    _, est = read_tum(out_dir / "trajectory.txt")
    to_world = store.poses_gt[0] @ np.linalg.inv(est[0])  # first camera ↔ first camera
    pts = means @ to_world[:3, :3].T + to_world[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(mesh_path)))
    scene.add_triangles(mesh)
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    return float(np.mean(d > far_mm))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "cpu.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="extra config override section.key=value (all combinations)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/endomd-ablation"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    ap.add_argument("--depth-corruption", action="store_true",
                    help="generate the sequences with lens artefacts in the depth too (debris "
                    "on the lens, drops at the refracted depth): the case that makes floaters")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = args.work / "data"
    console = Console(width=220)
    rows: dict[tuple[bool, bool], list[dict]] = {c: [] for c in COMBOS}
    t_start = time.perf_counter()
    for s in range(args.sequences):
        name = f"abl_{s:03d}"
        if not (data / name).is_dir():
            spec = SynthSpec(name=name, frames=args.frames, seed=100 + s, flush_count=1,
                             flush_frames=max(4, args.frames // 10), drop_count=4 + s % 3,
                             debris_count=2 + s % 2, depth_corruption=args.depth_corruption)
            generate_sequence(data, spec)
        base = load_config(args.config, list(args.overrides))
        store_path = args.work / f"{name}.h5"
        ingest_sequence(data / name, store_path, base.ingest, sequence_id=name)
        for memory, decomposition in COMBOS:
            cfg = load_config(args.config, list(args.overrides) + [
                f"memory.enabled={str(memory).lower()}",
                f"decomposition.enabled={str(decomposition).lower()}"])
            out = args.work / "out" / f"m{int(memory)}d{int(decomposition)}" / name
            t0 = time.perf_counter()
            run_slam_stage(store_path, out, cfg)
            seconds = time.perf_counter() - t0
            m = evaluate_sequence(out, cfg, data / "groundtruth" / name, store_path=store_path)
            with FrameStore(store_path) as store:
                fl = floaters(out, store, data / "groundtruth" / name / "mesh.ply")
            img, tm = m["images"], m["transient_masks"]
            row = {
                "sequence": name, "seconds": seconds,
                "psnr": img["composite_vs_observed"]["psnr_db"],
                "ssim": img["composite_vs_observed"]["ssim"],
                "clean_psnr": img["static_vs_clean"].get("psnr_db"),
                "clean_ssim": img["static_vs_clean"].get("ssim"),
                "depth_rmse": img["depth_rmse_mm"],
                "ate": m["trajectory"].get("ate_rmse_mm"),
                "iou": tm["no_flush"]["iou"] if tm.get("available") else None,
                "floaters": fl,
            }
            rows[(memory, decomposition)].append(row)
            console.print(f"{name} memory={memory} decomposition={decomposition}: "
                          + ", ".join(f"{k}={v:.3f}" for k, v in row.items()
                                      if isinstance(v, float)))
    depth = ", lens artefacts in the depth" if args.depth_corruption else ""
    table = Table(title=f"Ablation (Table 2): {args.sequences} synthetic sequences × "
                        f"{args.frames} frames{depth}, {args.config.name}, means over sequences")
    cols = [("psnr", "PSNR dB"), ("ssim", "SSIM"), ("clean_psnr", "static-vs-clean PSNR"),
            ("clean_ssim", "static-vs-clean SSIM"), ("depth_rmse", "depth RMSE mm"),
            ("ate", "ATE mm"), ("iou", "mask IoU (no flush)"), ("floaters", "floaters >2 mm"),
            ("seconds", "s/sequence")]
    table.add_column("memory")
    table.add_column("decomposition")
    for _, title in cols:
        table.add_column(title, justify="right")

    def mean(c, k):
        vals = [r[k] for r in rows[c] if r[k] is not None]
        return f"{np.mean(vals):.3f}" if vals else "—"

    for c in COMBOS:
        table.add_row("on" if c[0] else "off", "on" if c[1] else "off",
                      *[mean(c, k) for k, _ in cols])
    console.print(table)
    console.print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({f"m{int(a)}d{int(b)}": v for (a, b), v in rows.items()},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
