"""Per-sequence figures (matplotlib, Agg, PNG): trajectory, ρ_t with τ_ρ, a strip of renders."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_bytes_atomic
from endomd_batch.config import EndoMDConfig
from endomd_batch.data.framestore import FrameStore
from endomd_batch.evaluate.groundtruth import GroundTruth
from endomd_batch.evaluate.renders import StaticRenderer, TransientOutputs
from endomd_batch.evaluate.trajectory import associate
from endomd_batch.export.frames_csv import FrameRow, read_frames_csv
from endomd_batch.export.tum import read_tum
from endomd_batch.outputs_contract import PLOTS_DIR, SequenceOutputs

__all__ = ["PLOTS_DIR", "sequence_plots"]


def _figure(**kw):
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure  # no pyplot: no global state, no GUI

    return Figure(**kw)


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())
    return path


def _flags(rows: list[FrameRow]) -> dict[int, dict[str, bool]]:
    return {r.frame: {"closed": not r.gate, "reloc": r.relocalized
                      or r.path in ("relocalized", "reanchored")} for r in rows}


def trajectory_figure(out_dir: Path, rows: list[FrameRow], metrics: dict, path: Path) -> Path:
    """Estimate (aligned onto GT with the ATE's SE(3)) vs GT, top (x–z) and side (y–z) views."""
    outs = SequenceOutputs(out_dir)
    ts_e, P = read_tum(outs.trajectory)
    est = P[:, :3, 3]
    gt = None
    tr = metrics.get("trajectory", {})
    if tr.get("available") and outs.trajectory_gt.is_file():
        ts_g, Q = read_tum(outs.trajectory_gt)
        T = np.asarray(tr["alignment_gt_from_est"])
        est = est @ T[:3, :3].T + T[:3, 3]
        i_e, i_g = associate(ts_e, ts_g)
        gt = Q[i_g, :3, 3]
    flags = _flags(rows)
    frames = [int(round(t)) for t in ts_e]
    closed = np.asarray([flags.get(f, {}).get("closed", False) for f in frames])
    reloc = np.asarray([flags.get(f, {}).get("reloc", False) for f in frames])
    fig = _figure(figsize=(10, 4.2))
    for k, (a, b, name) in enumerate(((0, 2, "top view (x–z)"), (1, 2, "side view (y–z)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        if gt is not None:
            ax.plot(gt[:, b], gt[:, a], "-", color="0.3", lw=2, label="ground truth")
        ax.plot(est[:, b], est[:, a], "-", color="tab:blue", lw=1.2,
                label="estimate (SE(3)-aligned)" if gt is not None else "estimate")
        if closed.any():
            ax.plot(est[closed, b], est[closed, a], "x", color="tab:red", ms=6,
                    label="gate closed")
        if reloc.any():
            ax.plot(est[reloc, b], est[reloc, a], "^", color="tab:green", ms=7, mfc="none",
                    label="relocalized / re-anchored")
        ax.set_xlabel("z (mm)")
        ax.set_ylabel(("x", "y")[k] + " (mm)")
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    ate = tr.get("ate_rmse_mm")
    fig.suptitle(f"{out_dir.name}: trajectory" + (f" — ATE {ate:.3f} mm" if ate is not None else ""))
    fig.axes[0].legend(fontsize=8, loc="best")
    return _save(fig, path)


def rho_figure(out_dir: Path, rows: list[FrameRow], cfg: EndoMDConfig,
               gt: GroundTruth | None, path: Path) -> Path:
    """ρ_t per frame with the gate threshold τ_ρ; gate-closed (and flushed) frames shaded."""
    f = np.asarray([r.frame for r in rows])
    rho = np.asarray([r.rho for r in rows])
    closed = np.asarray([not r.gate for r in rows])
    tau = cfg.gate.min_match_fraction
    fig = _figure(figsize=(10, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    for i in f[closed]:
        ax.axvspan(i - 0.5, i + 0.5, color="tab:red", alpha=0.15, lw=0)
    if gt is not None and gt.labels:
        fl = [i for i in f if gt.labels.get(int(i), {}).get("flush", 0) > 0.5]
        ax.plot(fl, np.full(len(fl), 1.04), "s", color="tab:cyan", ms=4, label="flush (GT)")
    ax.plot(f, rho, "-o", ms=2.5, lw=1, color="tab:blue", label="ρ_t")
    ax.axhline(tau, color="tab:red", ls="--", lw=1, label=f"τ_ρ = {tau:g}")
    ax.set_ylim(-0.02, 1.08)
    ax.set_xlabel("frame")
    ax.set_ylabel("ρ_t")
    ax.set_title(f"{out_dir.name}: consistent-correspondence fraction (shaded: gate closed)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    return _save(fig, path)


def strip_figure(out_dir: Path, store: FrameStore, cfg: EndoMDConfig,
                 rows: list[FrameRow], path: Path) -> Path:
    """A few frames: observed / composite / static render / transient alpha."""
    outs = SequenceOutputs(out_dir)
    ts, P = read_tum(outs.trajectory)
    pose_of = {int(round(t)): T for t, T in zip(ts, P)}
    pos_of = {int(i): p for p, i in enumerate(store.frame_index)}
    frames = [r.frame for r in rows if r.frame in pose_of and r.frame in pos_of]
    k = min(cfg.evaluation.strip_frames, len(frames))
    pick = [frames[int(j)] for j in np.linspace(0, len(frames) - 1, k).round()] if k else []
    renderer = StaticRenderer(outs.static_ply, store.K, store.width,
                              store.height, cfg)
    tr = TransientOutputs(out_dir)
    fig = _figure(figsize=(2.4 * 4, 2.0 * max(k, 1) + 0.4))
    # the EXR's Y channel: α^t, or with lens evidence the evidence's call (README "Lens evidence")
    lens_on = cfg.decomposition.lens_evidence.enabled
    titles = ("observed", "composite Î", "static Î^s",
              "lens evidence mask (EXR Y)" if lens_on else "transient α^t")
    try:
        for r_i, i in enumerate(pick):
            obs = store.frame(pos_of[i]).rgb
            st = renderer(pose_of[i])
            comp = tr.composite(i, st.rgb)
            alpha = tr.alpha(i)
            panels = (obs, st.rgb if comp is None else comp, st.rgb,
                      np.zeros(obs.shape[:2]) if alpha is None else alpha)
            for c_i, img in enumerate(panels):
                ax = fig.add_subplot(k, 4, r_i * 4 + c_i + 1)
                if c_i == 3:
                    ax.imshow(img, cmap="magma", vmin=0, vmax=1)
                    if alpha is None:
                        ax.text(0.5, 0.5, "no transient\nfield", color="w", ha="center",
                                va="center", transform=ax.transAxes, fontsize=8)
                else:
                    ax.imshow(np.clip(img, 0, 255 if img.dtype == np.uint8 else 1))
                ax.set_xticks([])
                ax.set_yticks([])
                if r_i == 0:
                    ax.set_title(titles[c_i] + (" (= static)" if c_i == 1 and comp is None else ""),
                                 fontsize=9)
                if c_i == 0:
                    ax.set_ylabel(f"frame {i}", fontsize=9)
    finally:
        tr.close()
    return _save(fig, path)


def sequence_plots(out_dir: Path, cfg: EndoMDConfig | None = None,
                   metrics: dict | None = None, gt_dir: Path | None = None) -> list[Path]:
    """Write `<out_dir>/plots/{trajectory,rho,strip}.png`; returns the files written."""
    import json

    from endomd_batch.evaluate.groundtruth import default_gt_dir, load_groundtruth
    from endomd_batch.evaluate.sequence import run_config

    out_dir = Path(out_dir)
    outs = SequenceOutputs(out_dir)
    cfg = cfg if cfg is not None else run_config(out_dir)
    if metrics is None:
        mp = outs.metrics
        metrics = json.loads(mp.read_text()) if mp.is_file() else {}
    rows = read_frames_csv(outs.frames_csv)
    plots = outs.plots
    written = [trajectory_figure(out_dir, rows, metrics, plots / "trajectory.png")]
    store_path = outs.frame_store
    if store_path.is_file():
        with FrameStore(store_path) as store:
            gt_dir = gt_dir if gt_dir is not None else default_gt_dir(store.attrs, out_dir.name)
            gt = load_groundtruth(gt_dir, store) if gt_dir is not None else None
            written.append(rho_figure(out_dir, rows, cfg, gt, plots / "rho.png"))
            if outs.static_ply.is_file():
                written.append(strip_figure(out_dir, store, cfg, rows, plots / "strip.png"))
    else:
        written.append(rho_figure(out_dir, rows, cfg, None, plots / "rho.png"))
    return written
