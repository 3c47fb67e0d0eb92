"""Imports every command module so that each registers itself on the app."""

from endomd_batch.cli import ingest_cmd, process_cmd, slam_cmd, synth_cmd  # noqa: F401
from endomd_batch.cli import export_cmd, status_cmd  # noqa: F401
from endomd_batch.cli import evaluate_cmd, report_cmd  # noqa: F401
