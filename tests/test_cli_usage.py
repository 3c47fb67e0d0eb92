"""Usage errors of the CLI: click's one message and exit code, never a traceback."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("args, message", [
    (["nosuchcmd"], "No such command"),
    (["process", "--bogus", "x"], "No such option"),
    (["slam"], "Missing argument"),
])
def test_usage_errors_are_one_message_and_exit_2(args, message):
    r = subprocess.run([sys.executable, "-m", "endomd_batch", *args], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr
