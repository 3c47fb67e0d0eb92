"""The lens timeline of one sequence: where the view was dirty, frame by frame.

Per processed frame (frames.csv): the share of the image the exported transient mask covers —
mean(α^t ≥ evaluation.mask_threshold) over the pixels of `transient/NNNN.exr`'s `Y` channel (the
HDF5 copy in transient_renders.h5 where a frame has no EXR), the same share of the optional
`lens` channel (soft lens evidence) and frames.csv's optional `lens_fraction` column, ρ_t with
τ_ρ, the gate, and the flush intervals of the synthetic ground truth (labels.csv, flush > 0.5).
`lens_timeline.csv` holds the numbers; the page draws them with plotly; `lens_strip.png` shows
the observed frames of most coverage with the mask tinted over them.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endomd_batch.atomic import write_bytes_atomic, write_text_atomic
from endomd_batch.config import EndoMDConfig
from endomd_batch.errors import InputError
from endomd_batch.export.exr import CHANNEL, LENS_CHANNEL, mask_name, read_exr_channels
from endomd_batch.export.frames_csv import FrameRow
from endomd_batch.export.transient import MASK_DIR

# colours that stand out on the red-pink mucosa: the transient mask as a green tint (outlined
# where α^t ≥ the threshold), the lens evidence as a blue outline where the run exported it
TINT_RGB = np.array([40.0, 255.0, 60.0])
EDGE_RGB = (0, 150, 30)
LENS_RGB = (30, 80, 255)


def read_mask_channels(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W) float32 transient mask (`Y`) and, if the file has one, the `lens` channel."""
    ch = read_exr_channels(path)
    if CHANNEL not in ch:
        raise InputError(f"no '{CHANNEL}' channel (has {sorted(ch)})", path)
    return ch[CHANNEL], ch.get(LENS_CHANNEL)


@dataclass
class LensTimeline:
    frames: np.ndarray  # (N,) original frame indices, frames.csv order
    coverage: np.ndarray  # (N,) share of pixels with α^t ≥ threshold; NaN: no mask for the frame
    lens: np.ndarray | None  # (N,) share with lens evidence ≥ threshold; None: no lens channel
    lens_fraction: np.ndarray | None  # (N,) frames.csv's lens_fraction, if it has the column
    rho: np.ndarray  # (N,)
    gate_open: np.ndarray  # (N,) bool
    flush: np.ndarray | None  # (N,) bool from labels.csv; None without ground-truth labels
    tau: float
    threshold: float

    def flush_intervals(self) -> list[tuple[float, float]]:
        """Runs of consecutive flushed frames as [first − 0.5, last + 0.5] in frame units."""
        return _runs(self.frames, self.flush)

    def closed_intervals(self) -> list[tuple[float, float]]:
        return _runs(self.frames, ~self.gate_open)

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["frame", "mask_coverage", "lens_coverage", "lens_fraction", "rho", "gate",
                    "flush"])

        def fmt(a, i):
            return "" if a is None or not np.isfinite(a[i]) else f"{a[i]:.6f}"

        for i, f in enumerate(self.frames):
            w.writerow([int(f), fmt(self.coverage, i), fmt(self.lens, i),
                        fmt(self.lens_fraction, i), f"{self.rho[i]:.4f}",
                        int(self.gate_open[i]),
                        "" if self.flush is None else int(self.flush[i])])
        return buf.getvalue()


def _runs(frames: np.ndarray, on: np.ndarray | None) -> list[tuple[float, float]]:
    if on is None:
        return []
    out: list[tuple[float, float]] = []
    start = prev = None
    for f, v in zip(frames.tolist(), on.tolist()):
        if v and start is None:
            start = f
        elif not v and start is not None:
            out.append((start - 0.5, prev + 0.5))
            start = None
        prev = f
    if start is not None:
        out.append((start - 0.5, prev + 0.5))
    return out


def _lens_fractions(rows: list[FrameRow]) -> np.ndarray | None:
    """frames.csv's lens_fraction per row (NaN: an empty cell); None when no row has one (the
    writer writes the column only then)."""
    if all(r.lens_fraction is None for r in rows):
        return None
    return np.asarray([np.nan if r.lens_fraction is None else r.lens_fraction for r in rows],
                      np.float64)


def lens_timeline(out_dir: Path, rows: list[FrameRow], cfg: EndoMDConfig,
                  labels: dict[int, dict[str, float]] | None) -> LensTimeline:
    """The timeline's numbers from the run's outputs (masks read once, frame by frame)."""
    from endomd_batch.evaluate.renders import TransientOutputs

    frames = np.asarray([r.frame for r in rows], np.int64)
    thr = cfg.evaluation.mask_threshold
    cov = np.full(len(frames), np.nan)
    lens = np.full(len(frames), np.nan)
    has_lens = False
    exr_dir = Path(out_dir) / MASK_DIR
    tr = TransientOutputs(Path(out_dir))
    try:
        for k, f in enumerate(frames.tolist()):
            p = exr_dir / mask_name(f)
            if p.is_file():
                y, ln = read_mask_channels(p)
                if ln is not None:
                    has_lens = True
                    lens[k] = float(np.mean(ln >= thr))
            else:
                y = tr.alpha(f)
                if y is None:
                    continue
            cov[k] = float(np.mean(y >= thr))
    finally:
        tr.close()
    flush = None
    if labels:
        flush = np.asarray([labels.get(f, {}).get("flush", 0.0) > 0.5 for f in frames.tolist()])
    return LensTimeline(
        frames=frames, coverage=cov, lens=lens if has_lens else None,
        lens_fraction=_lens_fractions(rows), rho=np.asarray([r.rho for r in rows], np.float64),
        gate_open=np.asarray([r.gate for r in rows], bool), flush=flush,
        tau=cfg.gate.min_match_fraction, threshold=thr)


def _list(a: np.ndarray) -> list[float | None]:
    """Plain numbers in the page (null where there is none), not plotly's base64 arrays: the
    timeline is small, and its values stay readable in the HTML."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(a, np.float64)]


def timeline_figure(tl: LensTimeline, title: str):
    """A plotly figure: coverage (row 1), ρ_t with τ_ρ (row 2), the gate (row 3), flush intervals
    and gate-closed frames shaded across all rows."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.05,
                        row_heights=[0.5, 0.32, 0.18])
    x = tl.frames.tolist()
    pct = f"≥ {tl.threshold:g}"
    fig.add_trace(go.Scatter(x=x, y=_list(tl.coverage), name="transient mask coverage",
                             mode="lines+markers", marker_size=4, line_color="#1b9e3a",
                             hovertemplate=f"frame %{{x}}: %{{y:.1%}} of the image α^t {pct}"
                                           "<extra></extra>"), row=1, col=1)
    if tl.lens is not None:
        fig.add_trace(go.Scatter(x=x, y=_list(tl.lens), name="lens evidence coverage",
                                 mode="lines", line_color="#1e50ff",
                                 hovertemplate=f"frame %{{x}}: %{{y:.1%}} lens {pct}"
                                               "<extra></extra>"), row=1, col=1)
    if tl.lens_fraction is not None:
        fig.add_trace(go.Scatter(x=x, y=_list(tl.lens_fraction), name="lens_fraction (frames.csv)",
                                 mode="lines", line=dict(color="#1e50ff", dash="dot")),
                      row=1, col=1)
    fig.add_trace(go.Scatter(x=x, y=_list(tl.rho), name="ρ_t", mode="lines+markers", marker_size=3,
                             line_color="#1f77b4"), row=2, col=1)
    span = [min(x) - 0.5, max(x) + 0.5] if x else [0, 1]
    fig.add_trace(go.Scatter(x=span, y=[tl.tau, tl.tau],
                             name=f"τ_ρ = {tl.tau:g}", mode="lines",
                             line=dict(color="#d62728", dash="dash")), row=2, col=1)
    fig.add_trace(go.Scatter(x=x, y=tl.gate_open.astype(int).tolist(), name="gate (1 open, 0 closed)",
                             mode="lines", line_shape="hvh", line_color="#444"), row=3, col=1)
    # one rectangle per interval across all three rows (paper y), one legend entry per kind
    for intervals, name, color, op in ((tl.flush_intervals(), "flush (ground truth)", "#4fc3f7",
                                        0.25),
                                       (tl.closed_intervals(), "gate closed", "#d62728", 0.12)):
        for k, (a, b) in enumerate(intervals):
            fig.add_shape(type="rect", xref="x", yref="paper", x0=a, x1=b, y0=0, y1=1,
                          fillcolor=color, opacity=op, line_width=0, layer="below", name=name,
                          showlegend=k == 0, legendgroup=name)
    fig.update_yaxes(title_text="image covered", tickformat=".0%", rangemode="tozero",
                     row=1, col=1)
    fig.update_yaxes(title_text="ρ_t", range=[-0.02, 1.05], row=2, col=1)
    fig.update_yaxes(title_text="gate", range=[-0.15, 1.15], tickvals=[0, 1],
                     ticktext=["closed", "open"], row=3, col=1)
    fig.update_xaxes(title_text="frame", row=3, col=1)
    fig.update_layout(title=title, height=520, margin=dict(l=60, r=20, t=50, b=40),
                      template="plotly_white", hovermode="x unified",
                      legend=dict(orientation="h", y=-0.12))
    return fig


def top_coverage_frames(tl: LensTimeline, k: int) -> list[int]:
    """Up to k frames of most coverage (> 0), spread out: at least len/k processed frames apart
    so that one long event (a flush) does not fill the strip, the spacing halved while fewer
    than k fit; returned in time order."""
    cov = np.where(np.isfinite(tl.coverage), tl.coverage, -1.0)
    order = [int(i) for i in np.argsort(-cov, kind="stable") if cov[i] > 0]
    gap = max(1, len(cov) // max(k, 1))
    while True:
        picked: list[int] = []
        for i in order:
            if len(picked) == k:
                break
            if all(abs(i - j) >= gap for j in picked):
                picked.append(i)
        if len(picked) == min(k, len(order)) or gap == 1:
            return [int(tl.frames[i]) for i in sorted(picked)]
        gap = max(1, gap // 2)


def _tile(rgb: np.ndarray, mask: np.ndarray, lens: np.ndarray | None, threshold: float,
          width: int, label: str) -> np.ndarray:
    h, w = rgb.shape[:2]
    height = int(round(h * width / w))
    img = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    a = cv2.resize(np.clip(mask, 0, 1), (width, height), interpolation=cv2.INTER_LINEAR)
    img = img * (1 - 0.6 * a[..., None]) + TINT_RGB * (0.6 * a[..., None])
    img = np.ascontiguousarray(np.clip(img + 0.5, 0, 255).astype(np.uint8))
    edge, _ = cv2.findContours((a >= threshold).astype(np.uint8), cv2.RETR_EXTERNAL,
                               cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, edge, -1, EDGE_RGB, 1)
    if lens is not None:
        ln = cv2.resize(lens, (width, height), interpolation=cv2.INTER_LINEAR) >= threshold
        contours, _ = cv2.findContours(ln.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, LENS_RGB, 1)
    band = np.full((20, width, 3), 255, np.uint8)
    cv2.putText(band, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (30, 30, 30), 1,
                cv2.LINE_AA)
    return np.vstack([img, band])


def write_lens_strip(out_dir: Path, store, tl: LensTimeline, k: int, path: Path,
                     tile_width: int = 240) -> list[int]:
    """`path` (PNG): the observed frames of most coverage with the mask tinted over them.
    Returns the frames shown (none: no frame has any coverage, nothing is written)."""
    from endomd_batch.evaluate.renders import TransientOutputs

    pick = top_coverage_frames(tl, k)
    if not pick:
        return []
    pos_of = {int(i): p for p, i in enumerate(store.frame_index)}
    tiles = []
    tr = TransientOutputs(Path(out_dir))
    try:
        for f in pick:
            if f not in pos_of:
                continue
            p = Path(out_dir) / MASK_DIR / mask_name(f)
            y, ln = read_mask_channels(p) if p.is_file() else (tr.alpha(f), None)
            cov = tl.coverage[int(np.flatnonzero(tl.frames == f)[0])]
            tiles.append(_tile(store.frame(pos_of[f]).rgb, y, ln, tl.threshold, tile_width,
                               f"frame {f}: {cov:.1%} covered"))
    finally:
        tr.close()
    if not tiles:
        return []
    sep = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    row = np.hstack([t for tile in tiles for t in (tile, sep)][:-1])
    ok, png = cv2.imencode(".png", cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError("could not encode the lens strip", path)
    write_bytes_atomic(path, png.tobytes())
    return pick


def write_timeline_csv(tl: LensTimeline, path: Path) -> None:
    write_text_atomic(path, tl.to_csv())
