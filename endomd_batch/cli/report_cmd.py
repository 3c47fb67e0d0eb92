"""`endomd-batch report`: the cohort's HTML report (evaluates sequences that lack metrics)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from endomd_batch.errors import InputError
from endomd_batch.outputs_contract import REPORT_DIR, SequenceOutputs, sequence_output_dirs
from endomd_batch.paths import writable_dir


def report(
    output_root: Path = typer.Argument(..., help="A cohort's output root."),
    evaluate_missing: bool = typer.Option(
        True, help="Evaluate sequence folders that have outputs but no metrics.json yet."),
) -> None:
    """Write <output_root>/report/ (cohort table with mesh thumbnails, a page per sequence with
    its 3D view, lens timeline and plots); prints the page to open and the folder's size."""
    from endomd_batch.evaluate.sequence import evaluate_sequence
    from endomd_batch.report.assets import folder_size, human_size
    from endomd_batch.report.html import write_report

    if not output_root.is_dir():
        raise InputError("output root not found", output_root)
    writable_dir(output_root / REPORT_DIR, "report folder")
    console = Console(stderr=True)
    if evaluate_missing:
        for d in sequence_output_dirs(output_root):
            if not SequenceOutputs(d).is_evaluated():
                with console.status(f"evaluating {d.name}…"):
                    evaluate_sequence(d)
    with console.status("report…"):
        index = write_report(output_root)
    size, n_files = folder_size(index.parent)
    # stdout: the page to open (a file:// URL opens in any browser, offline); stderr: the size
    typer.echo(index.resolve().as_uri())
    console.print(f"report folder {index.parent}: {human_size(size)} in {n_files} files "
                  "(self-contained: copy or zip the folder as a whole)", soft_wrap=True)
