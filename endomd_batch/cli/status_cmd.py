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
    jobs: bool = typer.Option(
        False, "--jobs", help="One row per job (stage, attempts, worker, device, times) instead "
        "of one row per sequence."),
) -> None:
    """The cohort's state: a row per sequence (`--jobs`: per job), then errors and repairs."""
    output_root = resolve_output_root(output_root)
    if verify:
        _verify(output_root)
        return
    with open_existing(output_root) as ledger:
        ledger.requeue_dead()  # a job whose worker is gone is not shown as running
        rows = ledger.jobs()
    console = Console()
    if jobs:
        _jobs_table(console, output_root, rows)
    else:
        _sequences_table(console, output_root, rows)
    _problems(console, rows)


# one character per stage in the per-sequence view (legend printed under the table)
_CODE = {("done", "ran"): "✓", ("done", "unchanged"): "=", ("done", "fallback"): "!",
         "skipped": "-", "failed": "✗", "running": "▶", "pending": "·"}


def _code(r) -> str:
    if r.state == "done":
        return _CODE.get((r.state, r.outcome), "✓")
    return _CODE.get(r.state, "?")


def _sequences_table(console: Console, output_root: Path, rows) -> None:
    """A row per sequence: its state, a character per stage, its seconds (fits 80 columns)."""
    import rich.box

    stages: list[str] = []
    by_seq: dict[str, list] = {}
    for r in rows:
        if r.stage not in stages:
            stages.append(r.stage)
        by_seq.setdefault(r.seq_id, []).append(r)
    table = Table(title=f"ledger {output_root}", box=rich.box.SIMPLE_HEAD, padding=(0, 1),
                  caption="--jobs: a row per job")
    table.add_column("sequence", no_wrap=True)
    table.add_column("state", no_wrap=True)
    for st in stages:
        table.add_column(st[:2], justify="center", no_wrap=True)
    table.add_column("s", justify="right", no_wrap=True)
    for seq, rs in by_seq.items():
        by_stage = {r.stage: r for r in rs}
        states = {r.state for r in rs}
        state = next((s for s in ("failed", "running", "pending") if s in states), "done")
        style = _STYLE.get(state, "")
        table.add_row(seq, f"[{style}]{state}[/]",
                      *[_code(by_stage[st]) if st in by_stage else "" for st in stages],
                      f"{sum(r.seconds or 0.0 for r in rs):.1f}")
    console.print(table)
    console.print("stages: " + " ".join(f"{st[:2]} {st}" for st in stages), markup=False,
                  soft_wrap=True)
    console.print("✓ ran  = unchanged  ! fell back  - skipped  ✗ failed  ▶ running  · pending",
                  markup=False, soft_wrap=True)


def _jobs_table(console: Console, output_root: Path, rows) -> None:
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


def _problems(console: Console, rows) -> None:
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
