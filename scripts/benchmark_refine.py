"""The hindsight pass against its ceiling: each degraded sequence beside its clean-lens control.

For every generated sequence (the hard lens presets of `data/synth/presets.py`: films,
ball-lens and sliding drops, artefacts stuck from frame 0, small and large footprints) its paired
**clean-lens control** is the same spec with every lens artefact off (`SynthSpec.clean_lens`:
same colon, path, flushes and noise; the generator's clean frames as input). Runs, all with the
given config (cpu.yaml: memory and lens evidence on):

  online      the online SLAM's outputs (what `refine.enabled: false` exports)
  refined     the hindsight pass over them
  dec-off     the online SLAM with the decomposition off (the issue's "not below" bar)
  ceiling     the clean-lens control through the same pipeline, refined (and its online run)

and prints per sequence and run: static-vs-clean PSNR over the whole image and under the true
masks, ATE, mesh accuracy (mean distance of the mesh's vertices to the true surface) and
completeness (share of the true surface near the cameras within 1 mm of the mesh), floaters
(static Gaussians > 2 mm off the true surface), mask IoU on non-flush frames and within 8 frames
of onset, the share of pixels called on the clean lens, and the CPU seconds of SLAM and refine.

    .venv/bin/python scripts/benchmark_refine.py --seeds 300,301 --severity medium,high
    .venv/bin/python scripts/benchmark_ablation.py --refine ...   (the same)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchmark_ablation import floaters, mask_study  # noqa: E402

from endomd_batch.config import load_config  # noqa: E402
from endomd_batch.data.framestore import FrameStore  # noqa: E402
from endomd_batch.data.ingest import ingest_sequence  # noqa: E402
from endomd_batch.data.synth import SynthSpec, generate_sequence  # noqa: E402
from endomd_batch.data.synth.presets import hard_lens_options  # noqa: E402
from endomd_batch.evaluate.sequence import evaluate_sequence  # noqa: E402
from endomd_batch.export.mesh import export_mesh  # noqa: E402
from endomd_batch.export.tum import read_tum  # noqa: E402
from endomd_batch.job.refine_stage import run_refine_stage  # noqa: E402
from endomd_batch.job.slam_stage import run_slam_stage  # noqa: E402
from endomd_batch.outputs_contract import SequenceOutputs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SWITCHES = ("masks", "trajectory", "map")
NEAR_CAMERA_MM = 25.0  # true surface this close to a camera centre counts for completeness
COMPLETE_MM = 1.0


def mesh_scores(out_dir: Path, store: FrameStore, true_mesh: Path) -> dict:
    """Mesh accuracy (mm) and completeness of `out_dir/mesh.ply` in the true frame (aligned by
    the first camera, as `floaters`)."""
    outs = SequenceOutputs(out_dir)
    mesh = o3d.io.read_triangle_mesh(str(outs.mesh))
    if store.poses_gt is None or len(mesh.vertices) == 0:
        return {"mesh_acc": None, "mesh_complete": None}
    _, est = read_tum(outs.trajectory)
    to_world = store.poses_gt[0] @ np.linalg.inv(est[0])
    v = np.asarray(mesh.vertices) @ to_world[:3, :3].T + to_world[:3, 3]
    truth = o3d.io.read_triangle_mesh(str(true_mesh))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(truth))
    acc = float(np.mean(scene.compute_distance(o3d.core.Tensor(v.astype(np.float32))).numpy()))
    tv = np.asarray(truth.vertices)
    centres = store.poses_gt[:, :3, 3]
    near = np.zeros(len(tv), bool)
    for c in centres[::2]:
        near |= np.linalg.norm(tv - c, axis=1) < NEAR_CAMERA_MM
    est_scene = o3d.t.geometry.RaycastingScene()
    m = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    m.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    est_scene.add_triangles(m)
    d = est_scene.compute_distance(o3d.core.Tensor(tv[near].astype(np.float32))).numpy()
    return {"mesh_acc": acc, "mesh_complete": float(np.mean(d < COMPLETE_MM)) if near.any()
            else None}


def score(out_dir: Path, store_path: Path, gt_dir: Path, cfg, clean_lens: bool) -> dict:
    m = evaluate_sequence(out_dir, cfg, gt_dir, store_path=store_path)
    export_mesh(out_dir, store_path, cfg.export, cfg.render)
    with FrameStore(store_path) as store:
        study = mask_study(out_dir, store, gt_dir, cfg)
        mesh = mesh_scores(out_dir, store, gt_dir / "mesh.ply")
        fl = floaters(out_dir, store, gt_dir / "mesh.ply")
    nf = m["transient_masks"].get("no_flush", {}) if m["transient_masks"].get("available") else {}
    return {"static_psnr": m["images"]["static_vs_clean"].get("psnr_db"),
            "ate": m["trajectory"].get("ate_rmse_mm"), "floaters": fl, **mesh,
            "iou": None if clean_lens else nf.get("iou"),
            "iou_first8": None if clean_lens else study["iou_first8"],
            "called": study["called"], "_psnr_in_own": study["psnr_in"]}


def iou_films_ignored(out_dir: Path, store_path: Path, gt_dir: Path, nofilm_gt: Path) -> float:
    """Mask IoU on non-flush frames with the films' own pixels left out of the count (neither
    true nor false): a film changes contrast by a few % and moves with nothing, so no motion
    cue can call it; this is the figure for the artefacts motion can tell."""
    from endomd_batch.evaluate.groundtruth import load_groundtruth
    from endomd_batch.export.exr import mask_name, read_exr_channels

    tp = fp = fn = 0
    with FrameStore(store_path) as store:
        gt, nf = load_groundtruth(gt_dir, store), load_groundtruth(nofilm_gt, store)
        for i in (int(i) for i in store.frame_index):
            if gt.labels.get(i, {}).get("flush", 0.0) > 0.5:
                continue
            exr = SequenceOutputs(out_dir).masks / mask_name(i)
            if not exr.is_file():
                continue
            pred = read_exr_channels(exr)["Y"] >= 0.5
            truth, rest = gt.transient(i), nf.transient(i)
            keep = ~(truth & ~rest)  # not a film-only pixel
            tp += int((pred & rest & keep).sum())
            fp += int((pred & ~truth).sum())
            fn += int((~pred & rest).sum())
    return tp / max(tp + fp + fn, 1)


def psnr_under_masks(out_dir: Path, store_path: Path, gt_dir: Path, cfg, masks_gt: Path) -> float:
    """Static-vs-clean PSNR of `out_dir`'s map under the *degraded* sequence's true masks (the
    ceiling is scored under the same pixels as the run it bounds)."""
    with FrameStore(store_path) as store:
        return mask_study(out_dir, store, masks_gt, cfg)["psnr_in"]


def run_pair(args, name: str, spec: SynthSpec, console: Console) -> list[dict]:
    data, work = args.work / "data", args.work
    rows = []
    control = spec.clean_lens(name=f"{name}_clean")
    for sp in (spec, control):
        if not (data / sp.name).is_dir():
            generate_sequence(data, sp)
    cfg = load_config(args.config, list(args.overrides))
    cfg_off = load_config(args.config, list(args.overrides) + ["decomposition.enabled=false"])
    gt_deg = data / "groundtruth" / name
    nofilm = None
    if spec.film_count:  # the same sequence without its films: their pixels, by difference
        nf = spec.model_copy(update={"name": f"{name}_nofilm", "film_count": 0})
        if not (data / "groundtruth" / nf.name).is_dir():
            generate_sequence(data, nf)
        nofilm = data / "groundtruth" / nf.name
    for sp, runs in ((spec, ("full", "dec-off")), (control, ("full",))):
        store = work / f"{sp.name}.h5"
        ingest_sequence(data / sp.name, store, cfg.ingest, sequence_id=sp.name)
        gt = data / "groundtruth" / sp.name
        clean = sp is control
        for run in runs:
            c = cfg if run == "full" else cfg_off
            out = work / "out" / run / sp.name
            t0 = time.process_time()
            done = out / "online" / "slam_seconds.txt"
            if args.reuse_online and done.is_file():  # iterate on the pass alone
                slam_s = float(done.read_text())
            else:
                run_slam_stage(store, out / "online", c, resume=False)
                slam_s = time.process_time() - t0
                done.write_text(f"{slam_s}\n")
            kinds = [("online", out / "online")]
            refine_s = None
            refine_s: dict[str, float] = {}
            if run == "full":
                t0 = time.process_time()
                run_refine_stage(store, out, c, resume=False)
                refine_s["refined"] = time.process_time() - t0
                kinds.append(("refined", out))
                for switch in (SWITCHES if args.switches and not clean else ()):
                    alone = work / "out" / f"only-{switch}" / sp.name
                    if not (alone / "online").is_dir():
                        shutil.copytree(out / "online", alone / "online")
                    cs = load_config(args.config, list(args.overrides) + [
                        f"refine.{k}={str(k == switch).lower()}" for k in SWITCHES])
                    t0 = time.process_time()
                    run_refine_stage(store, alone, cs, resume=False)
                    refine_s[f"{switch} only"] = time.process_time() - t0
                    kinds.append((f"{switch} only", alone))
            for kind, d in kinds:
                label = ("ceiling " if clean else "") + (kind if run == "full" else "dec-off")
                row = {"sequence": name, "run": label, "slam_cpu_s": slam_s,
                       "refine_cpu_s": refine_s.get(kind),
                       **score(d, store, gt, c, clean)}
                row["psnr_in"] = (psnr_under_masks(d, store, gt, c, gt_deg) if clean
                                  else row["_psnr_in_own"])
                row["iou_nofilm"] = (None if clean or nofilm is None
                                     else iou_films_ignored(d, store, gt, nofilm))
                rows.append(row)
                console.print(f"{name} {label}: " + ", ".join(
                    f"{k}={v:.3f}" for k, v in row.items() if isinstance(v, float)))
    return rows


COLS = [("static_psnr", "static PSNR"), ("psnr_in", "PSNR under masks"), ("ate", "ATE mm"),
        ("mesh_acc", "mesh acc mm"), ("mesh_complete", "complete"), ("floaters", "floaters"),
        ("iou", "IoU"), ("iou_nofilm", "IoU films ignored"), ("iou_first8", "IoU ≤8"), ("called", "called"),
        ("slam_cpu_s", "SLAM cpu s"), ("refine_cpu_s", "refine cpu s")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="300,301", help="comma-separated generator seeds")
    ap.add_argument("--severity", default="medium,high",
                    help="comma-separated hard-lens presets, one per seed (cycled)")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--depth-corruption", default="",
                    help="comma-separated seeds whose sequences also corrupt the depth")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "cpu.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--work", type=Path, default=Path("/tmp/endomd-refine"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--switches", action="store_true",
                    help="also each of refine.masks, refine.trajectory, refine.map alone")
    ap.add_argument("--reuse-online", action="store_true",
                    help="keep the online SLAM outputs of an earlier run in --work (same "
                    "config): only the hindsight pass and the scoring run again")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    console = Console(width=220)
    seeds = [int(s) for s in args.seeds.split(",")]
    sev = args.severity.split(",")
    corrupt = {int(s) for s in args.depth_corruption.split(",") if s}
    rows = []
    t_start = time.perf_counter()
    for k, seed in enumerate(seeds):
        severity = sev[k % len(sev)]
        name = f"ref_{seed}_{severity}" + ("_depth" if seed in corrupt else "")
        spec = SynthSpec(name=name, frames=args.frames, width=337, height=270, seed=seed,
                         flush_count=2, flush_frames=max(4, args.frames // 12),
                         depth_corruption=seed in corrupt, **hard_lens_options(severity))
        rows += run_pair(args, name, spec, console)
    table = Table(title=f"Hindsight pass vs its clean-lens ceiling ({args.config.name}, "
                        f"{args.frames} frames)")
    table.add_column("sequence")
    table.add_column("run")
    for _, title in COLS:
        table.add_column(title, justify="right")
    for r in rows:
        table.add_row(r["sequence"], r["run"], *["—" if r.get(k) is None else f"{r[k]:.3f}"
                                                 for k, _ in COLS])
    console.print(table)
    console.print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
