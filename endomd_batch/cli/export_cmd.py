"""`endomd-batch export`: rebuild the exports (mesh.ply, then the coverage that ray-casts it) of
finished runs without the SLAM."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console

from endomd_batch.cli.folders import sequence_dirs
from endomd_batch.config import load_config
from endomd_batch.device import resolve_device
from endomd_batch.errors import EndoMDError
from endomd_batch.job.spec import JobSpec
from endomd_batch.job.stages import execute
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.paths import writable_file


def export_device(config_device: str) -> str:
    """The run's device when this machine has it, else the CPU (a mesh fused on the CPU from a
    GPU run's outputs differs from the GPU's only by the rasterizers' float rounding)."""
    return str(resolve_device(config_device, fall_back_to_cpu=True))


def export(
    path: Path = typer.Argument(..., help="A sequence output folder or a cohort output root."),
    set_: list[str] = typer.Option([], "--set", help="Override a setting (e.g. export.voxel_mm=1)."),
) -> None:
    """Re-export from each run's saved state (static PLY, trajectory, frames.csv, config.yaml)."""
    console = Console(stderr=True)
    failed = 0
    dirs = sequence_dirs(path)
    for out in dirs:  # before any work: every mesh can be written
        writable_file(SequenceOutputs(out).mesh, "mesh")
    for out in dirs:
        try:  # one folder's unreadable config fails that folder; the others are still exported
            cfg = load_config(SequenceOutputs(out).config, list(set_))
        except EndoMDError as exc:
            failed += 1
            print(f"error: {out.name}: {exc}", file=sys.stderr)
            continue
        for stage in ("export", "coverage"):  # the coverage reads the mesh just written
            spec = JobSpec(out.name, stage, "", str(out), None, None,
                           cfg.model_dump(mode="json"), force=True)
            res = execute(spec, export_device(cfg.device))
            if res.state == "failed":
                failed += 1
                print(f"error: {out.name}: {res.note}", file=sys.stderr)
                break
            console.print(f"{out.name}: {res.note or res.outcome} ({res.seconds:.1f} s)")
    if failed:
        raise typer.Exit(2)
