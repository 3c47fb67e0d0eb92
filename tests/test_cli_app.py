"""The CLI app is built explicitly from the command modules (imports one way), and torch loads
only after the entry point set OMP_WAIT_POLICY."""

import subprocess
import sys

import typer
from typer.main import get_command

from endomd_batch.cli.app import build_app

EXPECTED = {"evaluate", "export", "ingest", "process", "report", "slam", "status", "synth"}


def _names(app: typer.Typer) -> set[str]:
    return set(get_command(app).commands)


def test_the_app_has_every_command_and_building_it_twice_gives_the_same():
    a, b = build_app(), build_app()
    assert a is not b and _names(a) == _names(b) == EXPECTED


def _imported_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"import sys; {code}; print(*sys.modules)"],
                         capture_output=True, text=True, check=True).stdout.split()
    return set(out)


def test_a_command_module_does_not_import_the_app():
    mods = _imported_after("import endomd_batch.cli.slam_cmd, endomd_batch.cli.process_cmd")
    assert "endomd_batch.cli.slam_cmd" in mods and "endomd_batch.cli.app" not in mods


def test_the_entry_point_module_loads_no_torch_before_main_runs():
    mods = _imported_after("from endomd_batch.cli import main")
    assert "torch" not in mods and "endomd_batch.cli.app" not in mods
