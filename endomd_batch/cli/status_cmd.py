"""`endomd-batch status OUTPUT_ROOT`: the job ledger as a table."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from endomd_batch.batch.ledger import open_existing
from endomd_batch.cli.app import app

_STYLE = {"done": "green", "skipped": "cyan", "running": "yellow", "pending": "white",
          "failed": "bold red"}


def _when(t: float | None) -> str:
    return "" if t is None else time.strftime("%m-%d %H:%M:%S", time.localtime(t))


@app.command()
def status(
    output_root: Path = typer.Argument(..., help="A cohort's output root (holds ledger.sqlite)."),
) -> None:
    """Every job of the cohort: state, attempts, worker, device, times, errors."""
    with open_existing(output_root) as ledger:
        ledger.requeue_dead()  # a job whose worker is gone is not shown as running
        rows = ledger.jobs()
    console = Console()
    table = Table(title=f"ledger {output_root}")
    for col in ("sequence", "stage", "state", "outcome", "attempts", "worker", "device",
                "claimed", "finished", "seconds"):
        table.add_column(col)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r.state] = counts.get(r.state, 0) + 1
        style = _STYLE.get(r.state, "")
        table.add_row(r.seq_id, r.stage, f"[{style}]{r.state}[/]", r.outcome or "",
                      f"{r.attempts}/{r.max_attempts}", r.worker or "", r.device or "",
                      _when(r.claimed_at), _when(r.finished_at),
                      "" if r.seconds is None else f"{r.seconds:.1f}")
    console.print(table)
    console.print(", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "no jobs")
    # errors below the table, one line each, so they are never cut by a narrow terminal
    for r in rows:
        why = r.error if r.state != "skipped" else r.note
        if why and r.state != "done":
            console.print(f"{r.seq_id}/{r.stage} ({r.state}): {why}", markup=False,
                          soft_wrap=True)
