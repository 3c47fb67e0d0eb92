"""`<output_root>/report/index.html`: the cohort table, linking one page per sequence with its
plots. Images are PNG files next to the pages; CSS is inline; nothing is fetched from elsewhere."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

from endomd_batch.atomic import write_text_atomic
from endomd_batch.errors import InputError
from endomd_batch.evaluate.plots import PLOTS_DIR, sequence_plots
from endomd_batch.evaluate.sequence import METRICS_NAME
from endomd_batch.evaluate.summary import (
    COLUMNS,
    TABLE1,
    ablation_groups,
    is_ablation,
    mean_std,
    read_metrics,
    sequence_dirs,
    summary_rows,
    write_summary,
)

REPORT_DIR = "report"
CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em;
color:#222;background:#fff;max-width:1200px}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.5em}
table{border-collapse:collapse;margin:0.5em 0;font-size:0.9em}
th,td{border:1px solid #ccc;padding:0.25em 0.6em;text-align:right}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}
tr.stat td{background:#fafafa;font-weight:600}
img{max-width:100%;border:1px solid #ddd;margin:0.3em 0}
.na{color:#999}.note{color:#555;font-size:0.85em}
"""


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<title>{html.escape(title)}</title><style>{CSS}</style></head>'
            f'<body>\n{body}\n</body></html>\n')


def _num(x: float | None, decimals: int) -> str:
    return '<span class="na">n/a</span>' if x is None else f"{x:.{decimals}f}"


def _cohort_table(rows: list[dict]) -> str:
    cols = [c for c in COLUMNS if c[0] in TABLE1] + [c for c in COLUMNS if c[0] not in TABLE1]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, _, h, _ in cols)
    out = [f"<table><tr><th>Sequence</th><th>memory</th><th>decomp.</th>{head}</tr>"]
    for r in rows:
        sid = html.escape(r["sequence"])
        flags = "".join(f"<td>{'✓' if r[k] else ''}</td>" for k in ("memory", "decomposition"))
        cells = "".join(f"<td>{_num(r[n], d)}</td>" for n, _, _, d in cols)
        out.append(f'<tr><td><a href="{sid}/index.html">{sid}</a></td>{flags}{cells}</tr>')
    for label, k in (("mean", 0), ("std", 1)):
        cells = "".join(f"<td>{_num(mean_std([r[n] for r in rows])[k], d)}</td>"
                        for n, _, _, d in cols)
        out.append(f'<tr class="stat"><td>{label}</td><td></td><td></td>{cells}</tr>')
    out.append("</table>")
    return "\n".join(out)


def _ablation_table(rows: list[dict]) -> str:
    cols = [c for c in COLUMNS if c[0] in TABLE1]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, _, h, _ in cols)
    out = [f"<table><tr><th>Memory</th><th>Decomposition</th><th>n</th>{head}</tr>"]
    for (mem, dec), rs in ablation_groups(rows).items():
        cells = "".join(f"<td>{_num(mean_std([r[n] for r in rs])[0], d)}</td>"
                        for n, _, _, d in cols)
        out.append(f"<tr><td>{'✓' if mem else ''}</td><td>{'✓' if dec else ''}</td>"
                   f"<td>{len(rs)}</td>{cells}</tr>")
    out.append("</table>")
    return "\n".join(out)


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for k, v in d.items():
        if k in ("per_frame", "alignment_gt_from_est"):
            continue
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.extend(_flatten(v, key + "."))
        else:
            out.append((key, v))
    return out


def _metrics_table(m: dict) -> str:
    rows = []
    for k, v in _flatten(m):
        if isinstance(v, float):
            v = f"{v:.6g}"
        elif v is None:
            v = "n/a"
        rows.append(f"<tr><td>{html.escape(k)}</td><td style='text-align:left'>"
                    f"{html.escape(str(v))}</td></tr>")
    return "<table><tr><th>metric</th><th>value</th></tr>" + "".join(rows) + "</table>"


FIGURES = (
    ("trajectory.png", "Trajectory: estimate (SE(3)-aligned) vs ground truth; red × gate closed, "
                       "green △ relocalized or re-anchored."),
    ("rho.png", "ρ_t per frame with the gate threshold τ_ρ; shaded frames: gate closed."),
    ("strip.png", "Observed frame / composite Î = Î^t + (1 − α^t)·Î^s / static render Î^s / "
                  "transient alpha α^t, at the estimated poses."),
)


def sequence_page(seq_dir: Path, page_dir: Path) -> Path:
    m = read_metrics(seq_dir / METRICS_NAME)
    figs = []
    for name, caption in FIGURES:
        src = seq_dir / PLOTS_DIR / name
        if src.is_file():
            shutil.copyfile(src, page_dir / name)
            figs.append(f'<figure><img src="{name}" alt="{html.escape(caption)}">'
                        f'<figcaption class="note">{html.escape(caption)}</figcaption></figure>')
    sid = html.escape(seq_dir.name)
    body = (f'<p><a href="../index.html">← cohort</a></p><h1>Sequence {sid}</h1>\n'
            + "\n".join(figs)
            + "<h2>Metrics</h2>" + _metrics_table(m)
            + '<p class="note">All figures: <code>metrics.json</code> in the sequence folder.</p>')
    page = page_dir / "index.html"
    write_text_atomic(page, _page(f"{seq_dir.name} — endomd-batch", body))
    return page


def write_report(output_root: Path, make_plots: bool = True) -> Path:
    """Build `<output_root>/report/` from the evaluated sequences; returns index.html's path."""
    output_root = Path(output_root)
    dirs = sequence_dirs(output_root)
    if not dirs:
        raise InputError(f"no */{METRICS_NAME} under the output root: run evaluate first",
                         output_root)
    write_summary(output_root)
    rows = summary_rows(output_root)
    report = output_root / REPORT_DIR
    for d in dirs:
        if make_plots:
            sequence_plots(d, metrics=json.loads((d / METRICS_NAME).read_text()))
        (report / d.name).mkdir(parents=True, exist_ok=True)
        sequence_page(d, report / d.name)
    body = (f"<h1>Cohort {html.escape(output_root.name)}: {len(rows)} sequences</h1>"
            "<h2>Results (the paper's Table 1 columns first)</h2>" + _cohort_table(rows)
            + '<p class="note">PSNR / SSIM / LPIPS: composite vs observed frame; RMSE: static '
            "depth render at the estimated poses vs observed depth; ATE: camera centres after "
            "SE(3) Umeyama alignment; std: sample standard deviation over sequences; n/a: not "
            "available (the reason is in the sequence's metrics). "
            '<a href="summary.csv">summary.csv</a></p>')
    if is_ablation(rows):
        body += "<h2>Ablation (the paper's Table 2 layout)</h2>" + _ablation_table(rows)
    shutil.copyfile(output_root / "summary.csv", report / "summary.csv")
    index = report / "index.html"
    write_text_atomic(index, _page(f"{output_root.name} — endomd-batch report", body))
    return index
