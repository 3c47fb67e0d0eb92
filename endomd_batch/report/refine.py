"""The sequence page's "Hindsight pass" section: the online and the refined result side by side
(README "Hindsight pass"), or why the pass failed and that the online outputs were exported."""

from __future__ import annotations

import html
import json
from pathlib import Path

from endomd_batch.outputs_contract import SequenceOutputs

# (label, path in metrics.json, decimals, better: +1 higher, −1 lower)
ROWS = (
    ("static map vs clean frames, PSNR (dB)", ("images", "static_vs_clean", "psnr_db"), 2, 1),
    ("static map vs observed, depth RMSE (mm)", ("images", "depth_rmse_mm"), 3, -1),
    ("ATE RMSE (mm)", ("trajectory", "ate_rmse_mm"), 3, -1),
    ("mask IoU, non-flush frames", ("transient_masks", "no_flush", "iou"), 3, 1),
    ("mask precision", ("transient_masks", "no_flush", "precision"), 3, 1),
    ("mask recall", ("transient_masks", "no_flush", "recall"), 3, 1),
)


def _get(m: dict, path: tuple[str, ...]) -> float | None:
    for k in path:
        if not isinstance(m, dict):
            return None
        m = m.get(k)
    return m if isinstance(m, (int, float)) and not isinstance(m, bool) else None


def _fmt(x: float | None, decimals: int) -> str:
    return "n/a" if x is None else f"{x:.{decimals}f}"


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def refine_section(seq_dir: Path) -> str:
    """HTML for the sequence page; empty when the run had no hindsight pass."""
    outs = SequenceOutputs(seq_dir)
    run = _read(outs.refine_run)
    if run is None:
        return ""
    if run.get("status") != "ok":
        return ('<h2>Hindsight pass</h2><p class="error"><b>The hindsight pass failed</b> — '
                f"{html.escape(str(run.get('reason', 'no reason recorded')))}. The online "
                "outputs are exported in its place (the figures above are the online ones).</p>")
    refined, online = _read(outs.metrics), _read(outs.online.metrics)
    st = run.get("stats", {})
    head = (f"<p class='note'>{run.get('frames')} frames in {run.get('seconds', 0):.1f} s; "
            f"{st.get('poses_refined', 0)} poses refined, {st.get('pruned_unsupported', 0)} "
            f"unsupported Gaussians pruned, {run.get('n_static_online')} → "
            f"{run.get('n_static')} Gaussians. Online outputs: <code>online/</code>.</p>")
    if refined is None or online is None:
        return "<h2>Hindsight pass</h2>" + head
    cells = []
    for label, path, dec, better in ROWS:
        a, b = _get(online, path), _get(refined, path)
        if a is None and b is None:
            continue
        cls = ""
        if a is not None and b is not None and a != b:
            cls = " class='better'" if (b - a) * better > 0 else " class='worse'"
        cells.append(f"<tr><td>{html.escape(label)}</td><td>{_fmt(a, dec)}</td>"
                     f"<td{cls}>{_fmt(b, dec)}</td></tr>")
    return ("<h2>Hindsight pass</h2>" + head
            + "<table><tr><th>metric</th><th>online</th><th>refined</th></tr>"
            + "".join(cells) + "</table>")


def refine_cell(seq_dir: Path) -> str:
    """The cohort table's cell: the pass's gain on the static map (refined − online, static vs
    clean frames), "failed" when it fell back to the online outputs, empty without a pass."""
    outs = SequenceOutputs(seq_dir)
    run = _read(outs.refine_run)
    if run is None:
        return "<td></td>"
    if run.get("status") != "ok":
        why = html.escape(str(run.get("reason", "")))
        return f"<td class='worse' title='{why}'>failed: online exported</td>"
    path = ("images", "static_vs_clean", "psnr_db")
    a = _get(_read(outs.online.metrics) or {}, path)
    b = _get(_read(outs.metrics) or {}, path)
    if a is None or b is None:
        return "<td>ran</td>"
    cls = "better" if b > a else "worse" if b < a else ""
    return f"<td class='{cls}'>{b - a:+.2f} dB</td>"
