"""The sequence page's "Coverage" section: the share of the wall seen, the unrolled map
(coverage_map.png) and the blind spots with where they are and which frames passed them
(README "Coverage"); against ground truth where the run had it."""

from __future__ import annotations

import html
import shutil
from pathlib import Path

from endomd_batch.outputs_contract import COVERAGE_MAP_NAME, SequenceOutputs

MAX_LISTED = 20


def _truth_line(name: str, v: dict) -> str:
    if not v.get("available"):
        return f"<li>{html.escape(name)}: {html.escape(str(v.get('reason', 'n/a')))}</li>"
    recall = "n/a" if v["hole_recall"] is None else f"{v['hole_recall']:.2f}"
    return (f"<li>{html.escape(name)}: true share {v['fraction_true']:.3f} (error "
            f"{v['fraction_error']:+.3f}), blind-spot IoU {v['blind_iou']:.2f}, "
            f"{v['holes_found']} of {v['true_holes']} true holes ≥ {v['hole_min_mm2']:g} mm² "
            f"found (recall {recall}), {v['false_holes']} false</li>")


def _frames(r: list[int] | None) -> str:
    return "" if not r else f"{r[0]}–{r[1]}"


def coverage_section(seq_dir: Path, page_dir: Path, metrics: dict) -> str:
    """HTML for the sequence page; a note when the coverage stage left nothing."""
    outs = SequenceOutputs(seq_dir)
    cov = metrics.get("coverage") or {}
    if not cov.get("available") or not outs.coverage_map.is_file():
        why = cov.get("reason", "no coverage outputs")
        return f'<h2>Coverage</h2><p class="note">{html.escape(str(why))}.</p>'
    shutil.copyfile(outs.coverage_map, page_dir / COVERAGE_MAP_NAME)
    holes = cov.get("holes", [])
    head = (f"<p><b>{cov['fraction']:.1%}</b> of the modelled wall over "
            f"{cov['explored_length_mm']:.0f} mm of colon was seen by a reliable frame "
            f"({cov['observed_area_mm2']:.0f} of {cov['wall_area_mm2']:.0f} mm²); "
            f"{cov['n_holes']} blind spots ≥ the listing size.</p>")
    cap = ("The wall unrolled: arc length along the colon (mm from the first frame) left to "
           "right, clock angle top to bottom (0° = the first frame's image up, 90° its right). "
           "Green seen, pale red not seen, dark red the numbered blind spots. In the 3D view "
           "above they are the red layer over the mesh.")
    rows = "".join(
        f"<tr><td>{h['id']}</td><td>{h['area_mm2']:.1f}</td><td>{h['s_mm']:.1f}</td>"
        f"<td>{h['s_range_mm'][0]:.0f}–{h['s_range_mm'][1]:.0f}</td><td>{h['clock_deg']:.0f}°</td>"
        f"<td>{_frames(h.get('frames'))}</td></tr>" for h in holes[:MAX_LISTED])
    table = ("<table><tr><th>#</th><th>area (mm²)</th><th>s (mm)</th><th>s range</th>"
             "<th>clock</th><th>frames nearest</th></tr>" + rows + "</table>"
             + (f'<p class="note">{len(holes) - MAX_LISTED} smaller ones in coverage.json.</p>'
                if len(holes) > MAX_LISTED else ""))
    truths = [_truth_line(label, cov[k]) for k, label in
              (("vs_clear_lens", "against the generator's clear-lens truth"),
               ("vs_dataset", "against the dataset's coverage_mesh.obj")) if k in cov]
    return ("<h2>Coverage</h2>" + head
            + f'<figure><img src="{COVERAGE_MAP_NAME}" alt="{html.escape(cap)}">'
            f'<figcaption class="note">{html.escape(cap)}</figcaption></figure>'
            + table + (f"<ul>{''.join(truths)}</ul>" if truths else "")
            + '<p class="note">Files: <code>coverage.ply</code> (the tube model, per-vertex '
            "<code>observed</code>), <code>coverage_mesh.obj</code> (C3VDv2's convention), "
            "<code>coverage.json</code>.</p>")

