"""`evaluate_sequence`: every figure of one sequence's outputs → `<out_dir>/metrics.json`.

Each section of the JSON is either a set of figures or `{"available": false, "reason": …}`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_text_atomic
from endomd_batch.config import EndoMDConfig, load_config
from endomd_batch.errors import InputError
from endomd_batch.evaluate.runtime import runtime_metrics
from endomd_batch.evaluate.trajectory import associate, ate, rpe
from endomd_batch.export.frames_csv import read_frames_csv
from endomd_batch.export.tum import read_tum

METRICS_NAME = "metrics.json"
SCHEMA_VERSION = 1


def _unavailable(reason: str) -> dict:
    return {"available": False, "reason": reason}


def run_config(out_dir: Path) -> EndoMDConfig:
    """The resolved config a run saved beside its outputs (defaults if it saved none)."""
    path = out_dir / "config.yaml"
    return load_config(path if path.is_file() else None)


def trajectory_metrics(out_dir: Path) -> dict:
    est_path, gt_path = out_dir / "trajectory.txt", out_dir / "trajectory_gt.txt"
    if not est_path.is_file():
        raise InputError("no trajectory.txt: run the slam stage first", out_dir)
    if not gt_path.is_file():
        return _unavailable("no trajectory_gt.txt (the source has no ground-truth poses)")
    ts_e, P = read_tum(est_path)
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


def evaluate_sequence(out_dir: Path, cfg: EndoMDConfig | None = None,
                      gt_dir: Path | None = None) -> dict:
    """Evaluate one sequence output folder; writes and returns its metrics.json content."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError("sequence output folder not found", out_dir)
    cfg = cfg if cfg is not None else run_config(out_dir)
    frames_path = out_dir / "frames.csv"
    if not frames_path.is_file():
        raise InputError("no frames.csv: run the slam stage first", out_dir)
    rows = read_frames_csv(frames_path)
    metrics = {
        "schema_version": SCHEMA_VERSION,
        "sequence": out_dir.name,
        "trajectory": trajectory_metrics(out_dir),
        "runtime": runtime_metrics(rows),
    }
    write_text_atomic(out_dir / METRICS_NAME, json.dumps(metrics, indent=1, allow_nan=False) + "\n")
    return metrics
