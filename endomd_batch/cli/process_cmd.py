"""`endomd-batch process`: every stage for every sequence of a cohort manifest."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from endomd_batch.batch.cohort import RunOptions, run_cohort
from endomd_batch.batch.manifest import load_manifest
from endomd_batch.batch.workers import Event
from endomd_batch.outputs_contract import SUMMARY_NAME


class _FramesPerSecond(ProgressColumn):
    def render(self, task) -> Text:
        return Text("" if task.speed is None else f"{task.speed:.1f} fr/s", style="cyan")


class CohortDisplay:
    """One line per sequence (its current stage and frames) and an overall bar of SLAM frames."""

    def __init__(self, console: Console):
        self.progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TaskProgressColumn(), _FramesPerSecond(), TimeElapsedColumn(), TextColumn("ETA"),
            TimeRemainingColumn(), console=console, transient=False)
        self.overall = self.progress.add_task("[bold]cohort (slam frames)", total=None)
        self.tasks: dict[str, int] = {}
        self.slam_done: dict[str, int] = {}
        self.frames: dict[str, int] = {}
        self.failed: set[str] = set()  # sequences that will bring no SLAM frames

    def __enter__(self) -> CohortDisplay:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def _task(self, seq: str) -> int:
        if seq not in self.tasks:
            self.tasks[seq] = self.progress.add_task(seq, total=None)
        return self.tasks[seq]

    def _overall(self) -> None:
        known = [n for s, n in self.frames.items() if s not in self.failed]
        n_seq = max(len(set(self.tasks) - self.failed), len(known))
        est = sum(known) + (n_seq - len(known)) * (sum(known) / len(known) if known else 0)
        self.progress.update(self.overall, completed=sum(self.slam_done.values()),
                             total=est or None)

    def __call__(self, ev: Event) -> None:
        if ev.kind == "died":
            self.progress.console.print(f"[yellow]worker {ev.worker} died ({ev.note}); "
                                        "its job goes back to the queue")
            return
        if ev.seq_id is None:
            return
        t = self._task(ev.seq_id)
        if ev.kind == "start":
            self.progress.reset(t, total=None, description=f"{ev.seq_id} · {ev.stage}")
        elif ev.kind == "progress":
            self.progress.update(t, completed=ev.done, total=ev.total)
            if ev.stage == "slam":
                self.slam_done[ev.seq_id] = ev.done
                if ev.total:
                    self.frames[ev.seq_id] = ev.total
                self._overall()
        elif ev.kind == "end":
            finished = ev.state in ("done", "skipped")
            what = ev.outcome if finished else ev.state
            self.progress.update(t, description=f"{ev.seq_id} · {ev.stage} {what}")
            task = next(x for x in self.progress.tasks if x.id == t)
            if finished and task.total:  # a finished stage's bar is full, not "0/80 0%"
                self.progress.update(t, completed=task.total)
            if ev.state == "failed":
                self.failed.add(ev.seq_id)
            if ev.stage == "ingest" and ev.done:
                self.frames.setdefault(ev.seq_id, ev.done)
            if ev.stage == "slam" and ev.state == "done":
                self.slam_done[ev.seq_id] = self.frames.get(ev.seq_id, ev.done)
            self._overall()


def _print_summary(output_root: Path, console: Console) -> None:
    """The cohort's summary.csv and Table 1 (Table 2 for an ablation cohort), from the
    metrics.json of every sequence evaluated so far; nothing when none was."""
    from endomd_batch.evaluate.summary import is_ablation, summary_rows, table2, write_summary

    rows = summary_rows(output_root)
    if not rows:
        return
    console.print(write_summary(output_root))
    if is_ablation(rows):
        console.print(table2(rows))
    console.print(f"{output_root / SUMMARY_NAME}")


def process(
    manifest: Path = typer.Argument(..., help="Cohort manifest (YAML)."),
    set_: list[str] = typer.Option([], "--set", help="Override a setting for every sequence."),
    only: list[str] = typer.Option([], "--only", help="Process only these sequence ids."),
    force: bool = typer.Option(False, help="Redo stages even when their outputs are current."),
    workers: int | None = typer.Option(
        None, min=1, help="CPU worker processes (default 1; each gets cores/N torch threads)."),
    devices: str | None = typer.Option(
        None, help="cpu, or GPUs as cuda:0,cuda:1 (default: the config's device; auto = every "
        "visible GPU, else the CPU)."),
    executor: str = typer.Option("local", help="local (worker processes) or ray."),
    ray_address: str | None = typer.Option(
        None, help="Ray cluster address (default: a local Ray started for this run)."),
    restart: bool = typer.Option(
        False, help="Start every stage over: ignore the ledger's records and the SLAM checkpoints."),
    retries: int | None = typer.Option(
        None, min=0, help="Retries of a failed job before it is marked failed (default: the "
        "manifest's retries, else 2)."),
) -> None:
    """Process a cohort through the job ledger; failed sequences are reported, the rest finish."""
    m = load_manifest(manifest)
    console = Console(stderr=True)
    opts = RunOptions(workers=workers, devices=devices, executor=executor,
                      ray_address=ray_address, restart=restart, retries=retries)
    with CohortDisplay(console) as display:
        outcomes = run_cohort(m, list(set_), force=force, only=list(only) or None,
                              log=lambda msg: console.print(msg), options=opts, on_event=display)
    table = Table(title=f"cohort {m.cohort} → {m.output_root}")
    for col in ("sequence", "status", "stages", "seconds", "note"):
        table.add_column(col)
    for o in outcomes:
        stages = ", ".join(f"{k}: {v}" for k, v in o.stages.items())
        # a finished stage redone because an output was missing or not what the ledger recorded
        table.add_row(o.id, "ok" if o.ok else "FAILED", stages, f"{o.seconds:.1f}",
                      "; ".join(o.repairs))
    console.print(table)
    _print_summary(Path(m.output_root), console)
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        print(f"error: {o.id}: {o.message}", file=sys.stderr)
    if failed:
        raise typer.Exit(2)
