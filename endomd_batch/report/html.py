"""`<output_root>/report/`: `index.html` (the cohort table with three mesh thumbnails per sequence,
or the ledger's error for a failed one) and one page per sequence: the interactive 3D view (mesh
| Gaussians, trajectories, frusta), the lens timeline and strip, what the colours mean, the
figures and the metrics. Images are PNG files next to the pages, CSS is inline, and the one
script, `plotly.min.js`, is written once at the folder's top and referenced relatively: the
folder opens anywhere, from file://, with the network off."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

from endomd_batch.atomic import write_text_atomic
from endomd_batch.config import EndoMDConfig
from endomd_batch.errors import EndoMDError, InputError
from endomd_batch.evaluate.plots import sequence_plots
from endomd_batch.evaluate.sequence import run_config
from endomd_batch.evaluate.summary import (
    is_ablation,
    read_metrics,
    sequence_dirs,
    summary_rows,
    write_summary,
)
from endomd_batch.export.frames_csv import FrameRow, read_frames_csv
from endomd_batch.outputs_contract import (
    METRICS_NAME,
    REPORT_DIR,
    SUMMARY_NAME,
    SequenceOutputs,
)
from endomd_batch.report.assets import PLOTLY_JS, write_plotly_js
from endomd_batch.report.cohort_table import ablation_table, cohort_table
from endomd_batch.report.coverage import coverage_section
from endomd_batch.report.failures import SequenceState, ledger_states
from endomd_batch.report.refine import refine_section
from endomd_batch.report.thumbnails import VIEWS, write_thumbnails

__all__ = ["REPORT_DIR", "sequence_page", "write_report"]
PLOT_CONFIG = {"displaylogo": False, "responsive": True}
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
.scroll{overflow-x:auto}td.thumbs{white-space:nowrap;padding:2px;min-width:300px}
td.thumbs img{width:96px;max-width:none;margin:0 1px;border:0;vertical-align:middle}
tr.failed td{background:#fff4f4}td.error{color:#a40000;text-align:left;font-size:0.85em;
max-width:60em}.formula{font-family:ui-monospace,Menlo,Consolas,monospace;background:#f6f6f6;
padding:0.4em 0.6em;display:inline-block}p.error{color:#a40000}td.better{color:#0a6b0a}
td.worse{color:#a40000}
"""


def _page(title: str, body: str, script: str | None = None) -> str:
    """A page; `script`: a relative path to load in the head (the report's plotly bundle)."""
    head = f'<script src="{html.escape(script)}" charset="utf-8"></script>' if script else ""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<title>{html.escape(title)}</title><style>{CSS}</style>{head}</head>'
            f'<body>\n{body}\n</body></html>\n')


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


def colours_note(cfg: EndoMDConfig) -> str:
    """What the two layers' colours are, and the formula from the PLY's colour to what the scope
    saw (render.light_factor, the project's one definition of the light model)."""
    r = cfg.render
    on = r.light_falloff_exponent != 0.0 or r.light_cosine_exponent != 0.0
    state = (f"on in this run: k_f = {r.light_falloff_exponent:g}, d_ref = "
             f"{r.light_reference_mm:g} mm, k_c = {r.light_cosine_exponent:g}, c_min = "
             f"{r.light_cosine_min:g}, near = {r.near_mm:g} mm" if on else
             "off in this run (both exponents 0): the factor is 1, stored colour = seen colour")
    return (
        "<h3>What the colours mean</h3><p><b>mesh.ply</b> (left) is fused (TSDF) from the static "
        "map rendered <i>with</i> the light model at the keyframe poses: its colours are what the "
        "scope saw, darker where the wall was far from the tip. <b>static_gaussians.ply</b> "
        "(right) stores per Gaussian c = 0.5 + C0·f_dc (C0 = 0.28209479, the degree-0 SH band): "
        "with the light model on that is the <i>albedo</i>, the light divided out. The light "
        f"model (render.light_*) is {html.escape(state)}. A Gaussian at camera-frame position p, "
        "with normal n, was seen as</p>"
        '<p class="formula">c_seen = c · (d_ref / max(|p|, near))^k_f · '
        "max(|n·p| / |p|, c_min)^k_c</p>"
        '<p class="note">before alpha compositing and clipping to [0, 1]; the cosine factor '
        "applies only to Gaussians with a normal (nx, ny, nz ≠ 0) and k_c &gt; 0. The 3D view "
        "adds its own soft headlight shading to the mesh so that its shape reads.</p>")


def _figure_html(fig, div_id: str, post_script: str | None = None) -> str:
    import plotly.io as pio

    # a dict is the 3D view's figure, already complete (its big traces skip plotly's validators)
    return pio.to_html(fig, full_html=False, include_plotlyjs=False, div_id=div_id,
                       config=PLOT_CONFIG, post_script=post_script,
                       validate=not isinstance(fig, dict))


def _view3d_section(seq_dir: Path, m: dict, rows: list[FrameRow], K, size) -> str:
    from endomd_batch.report.view3d import (
        DIV_ID,
        LINK_CAMERAS_JS,
        scene_data,
        view_figure,
    )

    data = scene_data(seq_dir, m)
    fig = view_figure(data, rows, K, size)
    notes = []
    if data.mesh is None:
        notes.append("no readable mesh.ply (export did not run, failed or left a damaged file)")
    elif data.mesh_decimation is not None:
        notes.append(f"mesh decimated from {data.mesh_triangles_in} to {len(data.mesh[1])} "
                     f"triangles (open3d {data.mesh_decimation}, vertex colours kept)")
    if data.points is None:
        notes.append("no static_gaussians.ply")
    elif data.points_in > len(data.points[0]):
        notes.append(f"every k-th of {data.points_in} Gaussians shown ({len(data.points[0])})")
    return ("<h2>3D view</h2>" + _figure_html(fig, DIV_ID, LINK_CAMERAS_JS)
            + '<p class="note">Drag to rotate (both scenes turn together), scroll to zoom, '
            "right-drag to pan; click a legend entry to hide or show that layer in both scenes "
            "(double-click: only that layer). Ground truth is drawn in the map's frame (the "
            "inverse of the ATE's SE(3) alignment)"
            + (". " + "; ".join(html.escape(n) for n in notes) if notes else "") + ".</p>")


def _lens_section(seq_dir: Path, page_dir: Path, rows: list[FrameRow], cfg: EndoMDConfig,
                  store) -> str:
    from endomd_batch.evaluate.groundtruth import default_gt_dir, read_labels
    from endomd_batch.report.lens import (
        lens_timeline,
        timeline_figure,
        write_lens_strip,
        write_timeline_csv,
    )

    labels = None
    if store is not None:
        gt_dir = default_gt_dir(store.attrs, seq_dir.name)
        if gt_dir is not None and (gt_dir / "labels.csv").is_file():
            labels = read_labels(gt_dir / "labels.csv")
    tl = lens_timeline(seq_dir, rows, cfg, labels)
    # what the EXRs' Y channel holds: α^t, or with lens evidence on, the evidence's call
    what = ("m_t, the lens evidence's call" if cfg.decomposition.lens_evidence.enabled
            else "α^t")
    write_timeline_csv(tl, page_dir / "lens_timeline.csv")
    out = ["<h2>Lens timeline</h2>",
           _figure_html(timeline_figure(tl, f"{seq_dir.name}: where the view was dirty"),
                        "lens-timeline"),
           f'<p class="note">Top: share of the image the exported transient mask covers '
           f"({what} ≥ {tl.threshold:g}, transient/NNNN.exr)"
           + ("; the lens channel's share alike" if tl.lens is not None else "")
           + ". Middle: ρ_t and τ_ρ. Bottom: the gate. Shaded: gate closed (red)"
           + ("; flushes from the ground-truth labels (blue)" if tl.flush is not None
              else "; no ground-truth labels, so no flush intervals")
           + '. Numbers: <a href="lens_timeline.csv">lens_timeline.csv</a>.</p>']
    shown = write_lens_strip(seq_dir, store, tl, cfg.evaluation.strip_frames,
                             page_dir / "lens_strip.png") if store is not None else []
    if shown:
        cap = ("Observed frames at the moments of most mask coverage (spread out: one long "
               "event does not fill the strip), the exported mask tinted green (opacity 0.6 × the "
               f"mask, {what}; outlined where it is ≥ {tl.threshold:g})" + ("; blue outline: lens evidence"
                                             if tl.lens is not None else "") + ".")
        out.append(f'<figure><img src="lens_strip.png" alt="{html.escape(cap)}">'
                   f'<figcaption class="note">{html.escape(cap)}</figcaption></figure>')
    else:
        (page_dir / "lens_strip.png").unlink(missing_ok=True)
        out.append('<p class="note">No frame has any transient-mask coverage'
                   + ("" if store is not None else " (or no frames.h5 to show)") + ".</p>")
    return "\n".join(out)


def sequence_page(seq_dir: Path, page_dir: Path, state: SequenceState | None = None) -> Path:
    from endomd_batch.data.framestore import FrameStore

    outs = SequenceOutputs(seq_dir)
    m = read_metrics(outs.metrics)
    cfg = run_config(seq_dir)
    rows = read_frames_csv(outs.frames_csv)
    figs = []
    for name, caption in FIGURES:
        src = outs.plots / name
        if src.is_file():
            shutil.copyfile(src, page_dir / name)
            figs.append(f'<figure><img src="{name}" alt="{html.escape(caption)}">'
                        f'<figcaption class="note">{html.escape(caption)}</figcaption></figure>')
    sid = html.escape(seq_dir.name)
    store_path = outs.frame_store
    store = FrameStore(store_path) if store_path.is_file() else None
    try:
        K, size = (store.K, (store.width, store.height)) if store is not None else (None, None)
        view = _view3d_section(seq_dir, m, rows, K, size)
        lens = _lens_section(seq_dir, page_dir, rows, cfg, store)
    finally:
        if store is not None:
            store.close()
    failed = (f'<p class="error"><b>{"FAILED" if state.failed else "Not finished"}</b> — '
              f"{html.escape(state.message)}</p>" if state is not None else "")
    body = (f'<p><a href="../index.html">← cohort</a></p><h1>Sequence {sid}</h1>\n' + failed
            + view + refine_section(seq_dir) + coverage_section(seq_dir, page_dir, m)
            + colours_note(cfg) + lens + "<h2>Figures</h2>"
            + "\n".join(figs)
            + "<h2>Metrics</h2>" + _metrics_table(m)
            + '<p class="note">All figures: <code>metrics.json</code> in the sequence folder.</p>')
    page = page_dir / "index.html"
    write_text_atomic(page, _page(f"{seq_dir.name} — endomd-batch", body,
                                  script=f"../{PLOTLY_JS}"))
    return page


def write_report(output_root: Path, make_plots: bool = True) -> Path:
    """Build `<output_root>/report/` from the evaluated sequences and the ledger's failures;
    returns index.html's path."""
    output_root = Path(output_root)
    dirs = sequence_dirs(output_root)
    states, ledger_problem = ledger_states(output_root)
    if not dirs and not states:
        raise InputError(f"no */{METRICS_NAME} under the output root: run evaluate first",
                         output_root)
    report = output_root / REPORT_DIR
    report.mkdir(parents=True, exist_ok=True)
    rows = []
    if dirs:
        write_plotly_js(report)  # the sequence pages' one script; the index needs none
        write_summary(output_root)
        rows = summary_rows(output_root)
        shutil.copyfile(output_root / SUMMARY_NAME, report / SUMMARY_NAME)
    thumbs = set()
    for d in dirs:
        page_dir = report / d.name
        page_dir.mkdir(parents=True, exist_ok=True)
        for v in VIEWS:
            (page_dir / f"thumb_{v}.png").unlink(missing_ok=True)
        if SequenceOutputs(d).mesh.is_file():
            try:
                write_thumbnails(SequenceOutputs(d).mesh, page_dir)
                thumbs.add(d.name)
            except EndoMDError as exc:  # a damaged mesh: say so in its row, report the rest
                states.setdefault(d.name, SequenceState(d.name, True, f"thumbnails: {exc}"))
        try:  # a damaged output (PLY, EXR, metrics) fails its own page, not the cohort's report
            if make_plots:
                sequence_plots(d, metrics=json.loads(SequenceOutputs(d).metrics.read_text()))
            sequence_page(d, page_dir, states.get(d.name))
        except (EndoMDError, json.JSONDecodeError) as exc:
            state = states.setdefault(d.name, SequenceState(d.name, True, f"report: {exc}"))
            write_text_atomic(page_dir / "index.html", _page(
                f"{d.name} — endomd-batch", f"<h1>{html.escape(d.name)}</h1><p class=\"error\">"
                f"This sequence's page could not be built: {html.escape(state.message)}</p>"))
    n_failed = sum(st.failed for st in states.values())
    body = (f"<h1>Cohort {html.escape(output_root.name)}: {len(rows)} sequences evaluated"
            + (f", {n_failed} failed" if n_failed else "") + "</h1>"
            + (f'<p class="error">The job ledger could not be read: {html.escape(ledger_problem)}'
               "</p>" if ledger_problem else "")
            + "<h2>Results (the paper's Table 1 columns first)</h2>"
            + cohort_table(rows, states, thumbs, output_root)
            + '<p class="note">Thumbnails: mesh.ply from three fixed views along its principal '
            "axes (side: across its length; top; end: down its length), ray-cast on the CPU; "
            "a failed sequence shows its error from the job ledger. "
            "PSNR / SSIM / LPIPS: composite vs observed frame; RMSE: static "
            "depth render at the estimated poses vs observed depth; ATE: camera centres after "
            "SE(3) Umeyama alignment; std: sample standard deviation over sequences; n/a: not "
            "available (the reason is in the sequence's metrics). "
            + (f'<a href="{SUMMARY_NAME}">{SUMMARY_NAME}</a>' if dirs else "") + "</p>")
    if rows and is_ablation(rows):
        body += "<h2>Ablation (the paper's Table 2 layout)</h2>" + ablation_table(rows)
    index = report / "index.html"
    write_text_atomic(index, _page(f"{output_root.name} — endomd-batch report", body))
    return index
