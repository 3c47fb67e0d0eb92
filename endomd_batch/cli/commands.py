"""Imports every command module so that each registers itself on the app."""

from endomd_batch.cli import (  # noqa: F401
    evaluate_cmd,
    export_cmd,
    ingest_cmd,
    process_cmd,
    report_cmd,
    slam_cmd,
    status_cmd,
    synth_cmd,
)
