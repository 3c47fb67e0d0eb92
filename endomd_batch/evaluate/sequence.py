"""`evaluate_sequence`: every figure of one sequence's outputs → `<out_dir>/metrics.json`.

Each section of the JSON is either a set of figures or `{"available": false, "reason": …}`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_text_atomic
from endomd_batch.config import EndoMDConfig, load_config
from endomd_batch.data.framestore import FrameStore
from endomd_batch.errors import InputError
from endomd_batch.evaluate.coverage import coverage_metrics
from endomd_batch.evaluate.groundtruth import GroundTruth, default_gt_dir, load_groundtruth
from endomd_batch.evaluate.image import mask_scores, psnr, ssim, ssim_description
from endomd_batch.evaluate.lpips import lpips_metric
from endomd_batch.evaluate.renders import StaticRenderer, TransientOutputs
from endomd_batch.evaluate.runtime import runtime_metrics
from endomd_batch.evaluate.trajectory import associate, ate, rpe
from endomd_batch.export.frames_csv import FrameRow, read_frames_csv
from endomd_batch.export.tum import read_tum
from endomd_batch.outputs_contract import (
    GT_CLEAR_COVERAGE_NAME,
    MASK_DIR,
    METRICS_NAME,
    RENDERS_NAME,
    SequenceOutputs,
)

__all__ = ["METRICS_NAME", "evaluate_sequence", "run_config"]
SCHEMA_VERSION = 1


def _unavailable(reason: str) -> dict:
    return {"available": False, "reason": reason}


def run_config(out_dir: Path) -> EndoMDConfig:
    """The resolved config a run saved beside its outputs (defaults if it saved none)."""
    path = SequenceOutputs(out_dir).config
    return load_config(path if path.is_file() else None)


def trajectory_metrics(out_dir: Path) -> dict:
    outs = SequenceOutputs(out_dir)
    est_path, gt_path = outs.trajectory, outs.trajectory_gt
    if not est_path.is_file():
        raise InputError("no trajectory.txt: run the slam stage first", out_dir)
    ts_e, P = read_tum(est_path)
    if not gt_path.is_file():
        return _unavailable("no trajectory_gt.txt (the source has no ground-truth poses)")
    ts_g, Q = read_tum(gt_path)
    i_e, i_g = associate(ts_e, ts_g)
    if len(i_e) < 3:
        return _unavailable(f"only {len(i_e)} frames with both an estimate and ground truth")
    P, Q, ts = P[i_e], Q[i_g], ts_e[i_e]
    res = ate(P, Q)
    r_t, r_r = rpe(P, Q)
    return {
        "available": True,
        "n_frames": len(ts),
        "ate_rmse_mm": res.rmse_mm,
        "ate_mean_mm": res.mean_mm,
        "ate_median_mm": res.median_mm,
        "ate_max_mm": res.max_mm,
        "alignment": "SE(3) Umeyama of estimated onto ground-truth camera centres, no scale",
        "alignment_gt_from_est": res.alignment.tolist(),
        "rpe_trans_rmse_mm": float(np.sqrt(np.mean(r_t**2))),
        "rpe_rot_rmse_deg": float(np.sqrt(np.mean(r_r**2))),
        "rpe_definition": "consecutive processed frames, E = (Q_i^-1 Q_i+1)^-1 (P_i^-1 P_i+1)",
        "per_frame": {
            "frame": [int(round(t)) for t in ts],
            "ate_mm": res.errors_mm.tolist(),
            "rpe_trans_mm": [None] + r_t.tolist(),
            "rpe_rot_deg": [None] + r_r.tolist(),
        },
    }


def _mean(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def gate_metrics(rows: list[FrameRow], gt: GroundTruth | None) -> dict:
    """Gate closed (g_t = 0) as a detector of flushed frames (labels.csv `flush`)."""
    if gt is None or not gt.labels:
        return _unavailable("no labels.csv in the ground truth")
    rows = [r for r in rows if r.frame in gt.labels]
    if not rows:
        return _unavailable("labels.csv names none of the processed frames")
    closed = np.asarray([not r.gate for r in rows])
    flush = np.asarray([gt.labels[r.frame].get("flush", 0.0) > 0.5 for r in rows])
    tp = int(np.sum(closed & flush))
    return {
        "available": True,
        "definition": "positive = gate closed (frames.csv gate = 0); truth = labels.csv flush = 1",
        "n_frames": len(rows),
        "n_flush": int(flush.sum()),
        "n_closed": int(closed.sum()),
        "precision": tp / int(closed.sum()) if closed.any() else None,
        "recall": tp / int(flush.sum()) if flush.any() else None,
        "open_on_clean": float(np.mean(~closed[~flush])) if (~flush).any() else None,
    }


@dataclass
class _Scores:
    """What the evaluated frames add up to, frame by frame."""

    pf: dict[str, list] = field(default_factory=lambda: {k: [] for k in (
        "frame", "psnr_db", "ssim", "lpips", "depth_rmse_mm", "static_coverage",
        "clean_psnr_db", "clean_ssim", "clean_lpips", "mask_iou")})
    masks: dict[str, list] = field(default_factory=lambda: {"all": [[], []],
                                                            "no_flush": [[], []]})
    sq_sum: float = 0.0
    n_valid: int = 0
    n_composite: int = 0


def _score_frame(i: int, f, r, tr: TransientOutputs, gt: GroundTruth | None, lp, ev,
                 flush: bool, store: FrameStore, acc: _Scores) -> None:
    """Add frame `i` (its stored frame `f`, its static render `r`) to `acc`."""
    pf, win, sig = acc.pf, ev.ssim_window_px, ev.ssim_sigma_px
    obs = f.rgb.astype(np.float32) / 255.0
    comp = tr.composite(i, r.rgb)
    if comp is not None and comp.shape != obs.shape:
        raise InputError(f"transient render of frame {i} is {comp.shape[1]}x"
                         f"{comp.shape[0]}, the frames are {store.width}x{store.height}",
                         tr.h5_path)
    acc.n_composite += comp is not None
    comp = r.rgb if comp is None else comp
    pf["frame"].append(i)
    pf["psnr_db"].append(psnr(comp, obs))
    pf["ssim"].append(ssim(comp, obs, 1.0, win, sig))
    pf["lpips"].append(lp(comp, obs) if lp else None)
    d2 = (r.depth[f.valid] - f.depth[f.valid]).astype(np.float64) ** 2
    acc.sq_sum += float(d2.sum())
    acc.n_valid += int(d2.size)
    pf["depth_rmse_mm"].append(float(np.sqrt(d2.mean())) if d2.size else None)
    pf["static_coverage"].append(float(np.mean(r.alpha > 0.5)))
    clean = gt.clean(i) if gt is not None and gt.has("clean") else None
    if clean is not None:
        c = clean.astype(np.float32) / 255.0
        pf["clean_psnr_db"].append(psnr(r.rgb, c))
        pf["clean_ssim"].append(ssim(r.rgb, c, 1.0, win, sig))
        pf["clean_lpips"].append(lp(r.rgb, c) if lp else None)
    else:
        for k in ("clean_psnr_db", "clean_ssim", "clean_lpips"):
            pf[k].append(None)
    alpha = tr.alpha(i)
    truth = gt.transient(i) if gt is not None and gt.has("transient") else None
    if alpha is not None and truth is not None:
        if alpha.shape != truth.shape:
            raise InputError(f"transient alpha of frame {i} is {alpha.shape[1]}x"
                             f"{alpha.shape[0]}, the frames are {store.width}x"
                             f"{store.height}", tr.exr_dir)
        pred = alpha >= ev.mask_threshold
        pf["mask_iou"].append(mask_scores(pred, truth)["iou"])
        for k in (("all",) if flush else ("all", "no_flush")):
            acc.masks[k][0].append(pred)
            acc.masks[k][1].append(truth)
    else:
        pf["mask_iou"].append(None)


def _images_section(acc: _Scores, n_frames: int, ev, lp) -> dict:
    pf, win, sig = acc.pf, ev.ssim_window_px, ev.ssim_sigma_px
    lp_note = lp.description if lp else lpips_metric.unavailable_reason(ev.lpips_weights)
    has_clean = any(v is not None for v in pf["clean_psnr_db"])
    return {
        "available": True,
        "n_frames": n_frames,
        "render_stride_frames": ev.render_stride_frames,
        "ssim_definition": ssim_description(win, sig),
        "psnr_definition": "10 log10(1 / MSE) over all pixels and channels, images in [0, 1]; "
        "mean over frames",
        "lpips": lp_note,
        "composite_source": (
            f"{RENDERS_NAME} ({acc.n_composite} of {n_frames} frames) "
            "+ static render" if acc.n_composite else
            "static render only: the run exported no transient field (composite = static)"),
        "composite_vs_observed": {
            "psnr_db": _mean(pf["psnr_db"]), "ssim": _mean(pf["ssim"]),
            "lpips": _mean(pf["lpips"]),
        },
        "static_vs_clean": {
            "available": True, "psnr_db": _mean(pf["clean_psnr_db"]),
            "ssim": _mean(pf["clean_ssim"]), "lpips": _mean(pf["clean_lpips"]),
        } if has_clean else _unavailable("no clean ground-truth frames"),
        "depth_rmse_mm": float(np.sqrt(acc.sq_sum / acc.n_valid)) if acc.n_valid else None,
        "depth_definition": "sqrt(mean((D_static - D)^2)) over every valid observed depth pixel "
        "of the evaluated frames (pooled); static render at the estimated poses, 0 where empty",
        "static_coverage": _mean(pf["static_coverage"]),
        "per_frame": pf,
    }


def _transient_section(acc: _Scores, tr: TransientOutputs, gt: GroundTruth | None, ev) -> dict:
    if not tr.has_alpha:
        return _unavailable(f"the run exported no transient field ({MASK_DIR}/*.exr)")
    if gt is None or not gt.has("transient"):
        return _unavailable("no ground-truth transient masks")
    if not acc.masks["all"][0]:
        return _unavailable("no frame has both an exported alpha and a ground-truth mask")
    transient = {"available": True, "threshold": ev.mask_threshold,
                 "pooling": "pixels of all evaluated frames pooled"}
    for k, (pred, truth) in acc.masks.items():
        transient[k] = ({"n_frames": len(pred), **mask_scores(np.stack(pred), np.stack(truth))}
                        if pred else _unavailable("no frames"))
    return transient


def image_metrics(out_dir: Path, store: FrameStore, cfg: EndoMDConfig,
                  gt: GroundTruth | None, rows: list[FrameRow]) -> tuple[dict, dict]:
    """PSNR / SSIM / LPIPS, depth RMSE and transient-mask scores over the processed frames."""
    ev = cfg.evaluation
    outs = SequenceOutputs(out_dir)
    ply = outs.static_ply
    if not ply.is_file():
        reason = "no static_gaussians.ply"
        return _unavailable(reason), _unavailable(reason)
    ts, P = read_tum(outs.trajectory)
    pose_of = {int(round(t)): T for t, T in zip(ts, P)}
    pos_of = {int(i): p for p, i in enumerate(store.frame_index)}
    frames = [r.frame for r in rows][:: ev.render_stride_frames]
    frames = [i for i in frames if i in pose_of and i in pos_of]
    if not frames:
        reason = "no processed frame has both a pose and a frame in the store"
        return _unavailable(reason), _unavailable(reason)
    renderer = StaticRenderer(ply, store.K, store.width, store.height, cfg)
    tr = TransientOutputs(out_dir)
    lp = lpips_metric(ev.lpips_weights, renderer.device)
    flush_of = (lambda i: gt.labels.get(i, {}).get("flush", 0.0) > 0.5) if gt and gt.labels \
        else (lambda i: False)
    acc = _Scores()
    try:
        for i in frames:
            f = store.frame(pos_of[i])
            _score_frame(i, f, renderer(pose_of[i]), tr, gt, lp, ev, flush_of(i), store, acc)
    finally:
        tr.close()
    return _images_section(acc, len(frames), ev, lp), _transient_section(acc, tr, gt, ev)


def _coverage(outs: SequenceOutputs, store: FrameStore, gt: GroundTruth | None,
              trajectory: dict, store_path: Path) -> dict:
    """metrics.json's `coverage`, against the generator's clear-lens truth and the dataset's
    own coverage mesh (kept beside the store by ingest) where present."""
    truths = [("dataset", SequenceOutputs(store_path.parent).coverage_gt)]
    if gt is not None:
        truths.insert(0, ("clear_lens", gt.root / GT_CLEAR_COVERAGE_NAME))
    align = trajectory.get("alignment_gt_from_est")
    map_from_world = None
    if align is not None and store.poses_gt is not None:
        map_from_world = np.linalg.inv(store.poses_gt[0] @ np.asarray(align, np.float64))
    return coverage_metrics(outs.coverage_json, truths, map_from_world)


def evaluate_sequence(out_dir: Path, cfg: EndoMDConfig | None = None,
                      gt_dir: Path | None = None, *, store_path: Path | None = None) -> dict:
    """Evaluate one sequence output folder; writes and returns its metrics.json content.

    The frame store is `<out_dir>/frames.h5` unless `store_path` names another; ground truth is
    `gt_dir`, else `<dataset_root>/groundtruth/<id>` beside the store's source, when present.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError("sequence output folder not found", out_dir)
    cfg = cfg if cfg is not None else run_config(out_dir)
    outs = SequenceOutputs(out_dir)
    frames_path = outs.frames_csv
    if not frames_path.is_file():
        raise InputError("no frames.csv: run the slam stage first", out_dir)
    rows = read_frames_csv(frames_path)
    metrics = {
        "schema_version": SCHEMA_VERSION,
        "sequence": outs.sequence_id,
        "ablation": {"memory": cfg.memory.enabled, "decomposition": cfg.decomposition.enabled},
        "trajectory": trajectory_metrics(out_dir),
    }
    store_path = Path(store_path) if store_path is not None else outs.frame_store
    gt = None
    if store_path.is_file():
        with FrameStore(store_path) as store:
            name = outs.sequence_id
            gt_dir = gt_dir if gt_dir is not None else default_gt_dir(store.attrs, name)
            gt = load_groundtruth(gt_dir, store) if gt_dir is not None else None
            metrics["images"], metrics["transient_masks"] = image_metrics(
                out_dir, store, cfg, gt, rows)
            metrics["coverage"] = _coverage(outs, store, gt, metrics["trajectory"], store_path)
    else:
        reason = f"no frame store at {store_path}"
        metrics["images"] = metrics["transient_masks"] = metrics["coverage"] = _unavailable(reason)
    metrics["ground_truth"] = str(gt.root) if gt is not None else None
    metrics["gate"] = gate_metrics(rows, gt)
    run_info_path = outs.run_info
    run_info = None
    if run_info_path.is_file():
        try:
            run_info = json.loads(run_info_path.read_text())
        except (OSError, ValueError):
            raise InputError("not a readable JSON file", run_info_path) from None
    metrics["runtime"] = runtime_metrics(rows, run_info)
    write_text_atomic(outs.metrics, json.dumps(metrics, indent=1, allow_nan=False) + "\n")
    return metrics
