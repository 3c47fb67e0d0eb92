"""`endomd-batch slam`: the online SLAM over one frame store."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from endomd_batch.config import load_config
from endomd_batch.job.slam_stage import run_slam_stage
from endomd_batch.job.stages import sweep_partial_files
from endomd_batch.paths import writable_dir


def slam(
    store: Path = typer.Argument(..., help="HDF5 frame store written by `ingest`."),
    out: Path = typer.Argument(..., help="Output folder (trajectory, frames.csv, PLY, config)."),
    config: Path | None = typer.Option(None, help="Config YAML (default: built-in paper settings)."),
    set_: list[str] = typer.Option([], "--set", help="Override a setting: section.key=value."),
) -> None:
    """Track, gate, relocalize and map one sequence; write the per-sequence output contract."""
    cfg = load_config(config, list(set_))
    writable_dir(out)
    # what a killed earlier run left half-written (an EXR, a checkpoint), as `process` does
    sweep_partial_files(out)
    console = Console(stderr=True)
    with console.status("slam…") as status:
        def progress(done, total, log):
            status.update(f"slam {store.name}: frame {done}/{total} · {log.path.value} · "
                          f"ρ={log.rho:.2f} · {log.n_static} Gaussians")

        res = run_slam_stage(store, out, cfg, progress=progress,
                             report=lambda msg: console.print(f"[yellow]{msg}[/yellow]"))
    resumed = "" if res.resumed_from is None else f" (resumed after frame {res.resumed_from})"
    console.print(f"{out}: {res.n_frames} frames in {res.seconds:.1f} s{resumed}, "
                  f"{res.n_keyframes} keyframes, {res.n_static} static Gaussians")
