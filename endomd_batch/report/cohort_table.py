"""The report's cohort tables on `index.html`: a row per sequence with its mesh thumbnails and
summary.csv's figures (or the ledger's error for a failed one), and for an ablation cohort the
paper's Table 2 layout."""

from __future__ import annotations

import html
from pathlib import Path

from endomd_batch.evaluate.summary import COLUMNS, TABLE1, ablation_groups, mean_std
from endomd_batch.report.failures import SequenceState
from endomd_batch.report.refine import refine_cell
from endomd_batch.report.thumbnails import VIEWS


def _num(x: float | None, decimals: int) -> str:
    return '<span class="na">n/a</span>' if x is None else f"{x:.{decimals}f}"


def _thumbs_cell(sid: str, state: SequenceState | None, has_thumbs: bool) -> str:
    """Three thumbnails linking to the page; a failure's error instead (or, when an earlier
    run's outputs are still there, under them)."""
    why = (f'<div class="error">{html.escape(state.message)}</div>'
           if state is not None and (state.failed or not has_thumbs) else "")
    if has_thumbs:
        imgs = "".join(f'<img src="{sid}/thumb_{v}.png" alt="{sid}: mesh, {v} view" '
                       f'title="{v} view">' for v in VIEWS)
        return f'<td class="thumbs"><a href="{sid}/index.html">{imgs}</a>{why}</td>'
    return f'<td class="error">{why or "no mesh.ply"}</td>'


def cohort_table(rows: list[dict], states: dict[str, SequenceState],
                 thumbs: set[str], output_root: Path) -> str:
    """The cohort table: a row per evaluated sequence (thumbnails, switches, the hindsight
    pass's gain, summary.csv's columns with Table 1's first), a row per failed or unevaluated
    one with its error, then the mean and std rows."""
    cols = [c for c in COLUMNS if c[0] in TABLE1] + [c for c in COLUMNS if c[0] not in TABLE1]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, _, h, _ in cols)
    out = ['<div class="scroll"><table><tr><th>Sequence</th><th>mesh (side / top / end)</th>'
           f"<th>memory</th><th>decomp.</th><th>hindsight pass</th>{head}</tr>"]
    for r in rows:
        sid = html.escape(r["sequence"])
        st = states.get(r["sequence"])
        flags = "".join(f"<td>{'✓' if r[k] else ''}</td>" for k in ("memory", "decomposition"))
        cells = "".join(f"<td>{_num(r[n], d)}</td>" for n, _, _, d in cols)
        cls = ' class="failed"' if st is not None and st.failed else ""
        out.append(f'<tr{cls}><td><a href="{sid}/index.html">{sid}</a></td>'
                   f"{_thumbs_cell(sid, st, r['sequence'] in thumbs)}"
                   f"{flags}{refine_cell(output_root / r['sequence'])}{cells}</tr>")
    evaluated = {r["sequence"] for r in rows}
    for seq, st in sorted(states.items()):
        if seq in evaluated:
            continue
        label = "FAILED" if st.failed else "not evaluated"
        out.append(f'<tr class="failed"><td>{html.escape(seq)}</td><td class="error" '
                   f'colspan="{len(cols) + 4}"><b>{label}</b> — {html.escape(st.message)}</td>'
                   f"</tr>")
    for label, k in (("mean", 0), ("std", 1)):
        cells = "".join(f"<td>{_num(mean_std([r[n] for r in rows])[k], d)}</td>"
                        for n, _, _, d in cols)
        out.append(f'<tr class="stat"><td>{label}</td>{"<td></td>" * 4}{cells}</tr>')
    out.append("</table></div>")
    return "\n".join(out)


def ablation_table(rows: list[dict]) -> str:
    """Table 1's columns averaged per memory/decomposition combination (the paper's Table 2)."""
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
