"""The typer app, built from each stage's command: this module imports the command modules,
which know nothing of the app (imports go one way); `cli.main` runs it."""

from __future__ import annotations

import typer

from endomd_batch.cli.evaluate_cmd import evaluate
from endomd_batch.cli.export_cmd import export
from endomd_batch.cli.ingest_cmd import ingest
from endomd_batch.cli.process_cmd import process
from endomd_batch.cli.report_cmd import report
from endomd_batch.cli.slam_cmd import slam
from endomd_batch.cli.status_cmd import status
from endomd_batch.cli.synth_cmd import synth

COMMANDS = (evaluate, export, ingest, process, report, slam, status, synth)


def build_app() -> typer.Typer:
    """The `endomd-batch` app with every command (each named after its function)."""
    app = typer.Typer(
        name="endomd-batch",
        help="EndoMD-SLAM over cohorts of colonoscopy RGB-D recordings.",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )
    for command in COMMANDS:
        app.command()(command)
    return app


app = build_app()
