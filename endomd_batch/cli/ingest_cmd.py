"""`endomd-batch ingest`: one sequence folder → one HDF5 frame store."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from endomd_batch.config import load_config
from endomd_batch.data.ingest import FrameRange, ingest_sequence


def ingest(
    sequence_dir: Path = typer.Argument(..., help="A C3VDv2 (rgb/, depth/, pose.txt) or C3VD v1 sequence folder."),
    store: Path = typer.Argument(..., help="The HDF5 frame store to write."),
    intrinsics: Path | None = typer.Option(None, help="camera_intrinsics.txt (default: in the sequence's parent folder)."),
    width: int | None = typer.Option(None, help="Processed width in px (default: the config's)."),
    height: int | None = typer.Option(None, help="Processed height in px (default: the config's)."),
    frames: str | None = typer.Option(None, help="START:STOP:STRIDE, e.g. 0:300:2."),
    config: Path | None = typer.Option(None, help="Config YAML (default: built-in paper settings)."),
    set_: list[str] = typer.Option([], "--set", help="Override a setting: section.key=value."),
    force: bool = typer.Option(False, help="Re-ingest even if the store is up to date."),
) -> None:
    """Undistort and decode one sequence into a frame store (skipped when already current)."""
    overrides = list(set_)
    if width is not None:
        overrides.append(f"ingest.width_px={width}")
    if height is not None:
        overrides.append(f"ingest.height_px={height}")
    cfg = load_config(config, overrides)
    console = Console(stderr=True, soft_wrap=True)  # one line, however long the path
    rng = FrameRange.parse(frames) if frames else None
    with console.status("ingesting…") as status:
        res = ingest_sequence(
            sequence_dir, store, cfg.ingest, intrinsics_path=intrinsics, frames=rng, force=force,
            progress=lambda d, n: status.update(f"ingesting {sequence_dir.name}: {d}/{n} frames"),
        )
    if res.skipped:
        console.print(f"{store}: up to date ({res.n_frames} frames), skipped")
    else:
        console.print(f"{store}: {res.n_frames} frames in {res.seconds:.1f} s "
                      f"({res.n_frames / max(res.seconds, 1e-9):.1f} frames/s)")
