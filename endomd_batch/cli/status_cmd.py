"""`endomd-batch status OUTPUT_ROOT [--verify]`: the job ledger as a table, or a check of the
finished jobs' files against what the ledger recorded."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from endomd_batch.batch.ledger import FINISHED, Ledger, open_existing
from endomd_batch.job.records import verify_cohort

_STYLE = {"done": "green", "skipped": "cyan", "running": "yellow", "pending": "white",
          "failed": "bold red"}


def _when(t: float | None) -> str:
    return "" if t is None else time.strftime("%m-%d %H:%M:%S", time.localtime(t))


def resolve_output_root(path: Path) -> Path:
    """A cohort's output root, or the manifest `process` takes (its output_root)."""
    if path.is_file() and path.suffix.lower() in (".yaml", ".yml"):
        from endomd_batch.batch.manifest import load_manifest

        return Path(load_manifest(path).output_root)
    return path


def status(
    output_root: Path = typer.Argument(..., help="A cohort's output root (holds ledger.sqlite), "
                                       "or its manifest."),
    verify: bool = typer.Option(
        False, "--verify", help="Check every finished job's files (size, sha256) against the "
        "ledger instead; runs nothing. Exit 1 when a file is missing or differs."),
) -> None:
    """Every job of the cohort: state, attempts, worker, device, times, errors."""
    output_root = resolve_output_root(output_root)
    if verify:
        _verify(output_root)
        return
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
        elif r.repair and r.state == "done":  # its last run redid it: an output was damaged
            console.print(f"{r.seq_id}/{r.stage} ({r.state}): {r.repair}", markup=False,
                          soft_wrap=True)


def _verify(output_root: Path) -> None:
    """One line per damaged (or unverifiable) file on stderr, a count on stdout."""
    with open_existing(output_root) as ledger:
        rows = ledger.jobs()
        jobs = _finished(ledger, rows)
    n_open = sum(r.state not in FINISHED for r in rows)
    t0 = time.perf_counter()
    checked, problems = verify_cohort(jobs)
    for p in problems:
        print(f"error: {p.line()}", file=sys.stderr)
    unfinished = f"; {n_open} jobs not finished, not checked" if n_open else ""
    print(f"verified {checked} files of {len(jobs)} finished jobs in "
          f"{time.perf_counter() - t0:.1f} s: {len(problems)} problems{unfinished}")
    if problems:
        raise typer.Exit(1)


def _finished(ledger: Ledger, rows: list) -> list[tuple[str, str, Path, tuple, dict | None]]:
    """(sequence, stage, output folder, the ledger's records, the job's config) per finished
    job of `rows` (the ledger's jobs, read once)."""
    out = []
    for r in rows:
        if r.state in FINISHED:
            spec = json.loads(r.spec)
            out.append((r.seq_id, r.stage, Path(spec["out_dir"]),
                        ledger.outputs(r.seq_id, r.stage), spec.get("config")))
    return out
