"""Cohort tables: `<output_root>/summary.csv` (a row per sequence, then mean and std rows) and
terminal tables laid out like the paper's Table 1 (and Table 2 for ablation cohorts)."""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path

import numpy as np
from rich.table import Table

from endomd_batch.atomic import write_text_atomic
from endomd_batch.errors import InputError
from endomd_batch.outputs_contract import METRICS_NAME, SUMMARY_NAME, evaluated_dirs

# (column, path into metrics.json, Table-1 header, decimals)
COLUMNS: tuple[tuple[str, tuple[str, ...], str, int], ...] = (
    ("psnr_db", ("images", "composite_vs_observed", "psnr_db"), "PSNR ↑", 2),
    ("ssim", ("images", "composite_vs_observed", "ssim"), "SSIM ↑", 3),
    ("lpips", ("images", "composite_vs_observed", "lpips"), "LPIPS ↓", 3),
    ("depth_rmse_mm", ("images", "depth_rmse_mm"), "RMSE (mm) ↓", 2),
    ("ate_rmse_mm", ("trajectory", "ate_rmse_mm"), "ATE (mm) ↓", 2),
    ("clean_psnr_db", ("images", "static_vs_clean", "psnr_db"), "static/clean PSNR", 2),
    ("clean_ssim", ("images", "static_vs_clean", "ssim"), "static/clean SSIM", 3),
    ("rpe_trans_rmse_mm", ("trajectory", "rpe_trans_rmse_mm"), "RPE (mm)", 3),
    ("mask_iou", ("transient_masks", "no_flush", "iou"), "mask IoU", 3),
    ("mask_f1", ("transient_masks", "no_flush", "f1"), "mask F1", 3),
    ("coverage", ("coverage", "fraction"), "coverage", 3),
    ("gate_precision", ("gate", "precision"), "gate P", 3),
    ("gate_recall", ("gate", "recall"), "gate R", 3),
    ("tracking_s_per_frame", ("runtime", "tracking_s_per_frame"), "track s/frame", 3),
    ("mapping_s_per_frame", ("runtime", "mapping_s_per_frame"), "map s/frame", 3),
    ("fps", ("runtime", "fps"), "FPS", 2),
)
TABLE1 = ("psnr_db", "ssim", "lpips", "depth_rmse_mm", "ate_rmse_mm")


def _get(d: dict, path: tuple[str, ...]) -> float | None:
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return float(d) if isinstance(d, (int, float)) and not isinstance(d, bool) else None


def sequence_dirs(output_root: Path) -> list[Path]:
    """Sequence folders of an output root: those holding a metrics.json, sorted by name."""
    return evaluated_dirs(output_root)


def read_metrics(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"not a readable metrics file ({exc})", path) from None
    if not isinstance(data, dict):
        raise InputError("not a metrics object", path)
    return data


def summary_rows(output_root: Path) -> list[dict]:
    """One dict per sequence: id, ablation switches and every COLUMNS value (None = n/a)."""
    rows = []
    for d in sequence_dirs(output_root):
        m = read_metrics(d / METRICS_NAME)
        ab = m.get("ablation", {})
        row = {"sequence": d.name, "memory": ab.get("memory"), "decomposition": ab.get("decomposition")}
        row.update({name: _get(m, path) for name, path, _, _ in COLUMNS})
        rows.append(row)
    return rows


def mean_std(values: list[float | None]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (ddof = 1) of the available values."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return None, None
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else None


def _fmt(x, digits: int = 6) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return ""
    if isinstance(x, bool):
        return str(int(x))
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def format_summary_csv(rows: list[dict]) -> str:
    names = [c[0] for c in COLUMNS]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["sequence", "memory", "decomposition", *names])
    for r in rows:
        w.writerow([r["sequence"], _fmt(r["memory"]), _fmt(r["decomposition"]),
                    *(_fmt(r[n], 9) for n in names)])
    stats = {n: mean_std([r[n] for r in rows]) for n in names}
    w.writerow(["mean", "", "", *(_fmt(stats[n][0], 9) for n in names)])
    w.writerow(["std", "", "", *(_fmt(stats[n][1], 9) for n in names)])
    return buf.getvalue()


def _cell(x: float | None, decimals: int) -> str:
    return "n/a" if x is None else f"{x:.{decimals}f}"


def _pm(values: list[float | None], decimals: int) -> str:
    m, s = mean_std(values)
    if m is None:
        return "n/a"
    return f"{m:.{decimals}f}" + ("" if s is None else f" ± {s:.{decimals}f}")


def table1(rows: list[dict], title: str = "") -> Table:
    """The paper's Table 1 layout: a row per sequence, then the cohort mean ± std."""
    cols = [c for c in COLUMNS if c[0] in TABLE1]
    t = Table(title=title or "Table 1 layout: composite vs observed; static depth; SE(3) ATE",
              caption="mean ± sample std over sequences; n/a = not available (see metrics.json)")
    t.add_column("Sequence")
    for _, _, head, _ in cols:
        t.add_column(head, justify="right")
    for r in rows:
        t.add_row(r["sequence"], *(_cell(r[n], d) for n, _, _, d in cols))
    t.add_section()
    t.add_row("mean ± std", *(_pm([r[n] for r in rows], d) for n, _, _, d in cols))
    return t


def is_ablation(rows: list[dict]) -> bool:
    return len({(r["memory"], r["decomposition"]) for r in rows}) > 1


def ablation_groups(rows: list[dict]) -> dict[tuple[bool, bool], list[dict]]:
    """Rows by (memory, decomposition) setting, sorted as the paper's Table 2."""
    groups: dict[tuple[bool, bool], list[dict]] = {}
    for r in rows:
        groups.setdefault((bool(r["memory"]), bool(r["decomposition"])), []).append(r)
    return dict(sorted(groups.items()))


def table2(rows: list[dict]) -> Table:
    """The paper's Table 2 layout: one row per (memory, decomposition) setting, means."""
    cols = [c for c in COLUMNS if c[0] in TABLE1]
    t = Table(title="Table 2 layout: ablation (mean over the sequences of each setting)")
    for h in ("Baseline", "Memory", "Decomposition", "n"):
        t.add_column(h, justify="center")
    for _, _, head, _ in cols:
        t.add_column(head, justify="right")
    for (mem, dec), rs in ablation_groups(rows).items():
        t.add_row("✓", "✓" if mem else "", "✓" if dec else "", str(len(rs)),
                  *(_cell(mean_std([r[n] for r in rs])[0], d) for n, _, _, d in cols))
    return t


STALE_TEMPORARY_S = 60.0  # a few kB written and fsynced: a temporary this old was left by a kill


def sweep_stale_temporaries(folder: Path, name: str) -> int:
    """Remove the temporaries of `folder/name` (atomic.py's `.<name>.*.part*`) that a killed
    writer left; a younger one may be another command's write in progress and stays."""
    n = 0
    for p in folder.glob(f".{name}.*.part*"):
        try:
            if time.time() - p.stat().st_mtime > STALE_TEMPORARY_S:
                p.unlink()
                n += 1
        except FileNotFoundError:
            continue
    return n


def write_summary(output_root: Path) -> Table:
    """Write `<output_root>/summary.csv` from every sequence's metrics.json; return Table 1
    (a rich Table; for an ablation cohort the caller may also print `table2(summary_rows(...))`)."""
    output_root = Path(output_root)
    rows = summary_rows(output_root)
    if not rows:
        raise InputError(f"no */{METRICS_NAME} under the output root: run evaluate first",
                         output_root)
    sweep_stale_temporaries(output_root, SUMMARY_NAME)
    write_text_atomic(output_root / SUMMARY_NAME, format_summary_csv(rows))
    return table1(rows, title=f"{output_root.name}: {len(rows)} sequences")
