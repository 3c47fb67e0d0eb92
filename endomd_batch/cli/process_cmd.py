"""`endomd-batch process`: every stage for every sequence of a cohort manifest."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from endomd_batch.batch.cohort import run_cohort
from endomd_batch.batch.manifest import load_manifest
from endomd_batch.cli.app import app


@app.command()
def process(
    manifest: Path = typer.Argument(..., help="Cohort manifest (YAML)."),
    set_: list[str] = typer.Option([], "--set", help="Override a setting for every sequence."),
    only: list[str] = typer.Option([], "--only", help="Process only these sequence ids."),
    force: bool = typer.Option(False, help="Redo stages even when their outputs are current."),
) -> None:
    """Process a cohort; failed sequences are reported and the others still finish."""
    m = load_manifest(manifest)
    console = Console(stderr=True)
    with console.status(f"cohort {m.cohort}") as status:
        outcomes = run_cohort(
            m, list(set_), force=force, only=list(only) or None,
            progress=lambda sid, stage, d, n: status.update(f"{sid}: {stage} {d}/{n}"),
            log=lambda msg: console.print(msg),
        )
    table = Table(title=f"cohort {m.cohort} → {m.output_root}")
    for col in ("sequence", "status", "stages", "seconds"):
        table.add_column(col)
    for o in outcomes:
        stages = ", ".join(f"{k}: {v}" for k, v in o.stages.items())
        table.add_row(o.id, "ok" if o.ok else "FAILED", stages, f"{o.seconds:.1f}")
    console.print(table)
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        print(f"error: {o.id}: {o.message}", file=sys.stderr)
    if failed:
        raise typer.Exit(2)
