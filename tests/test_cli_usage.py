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


def test_a_finished_stage_shows_a_full_bar_not_its_last_progress():
    """process's display: evaluate reported 0/80 when it began; once it ends its line reads
    80/80 (it said `evaluate ran 0/80 0%`)."""
    import io

    from rich.console import Console

    from endomd_batch.batch.workers import Event
    from endomd_batch.cli.process_cmd import CohortDisplay

    console = Console(file=io.StringIO(), width=120)
    with CohortDisplay(console) as display:
        display(Event("start", "s1", "evaluate"))
        display(Event("progress", "s1", "evaluate", done=0, total=80))
        display(Event("end", "s1", "evaluate", done=0, state="done", outcome="ran"))
        (task,) = [t for t in display.progress.tasks if t.id == display.tasks["s1"]]
        assert task.completed == task.total == 80
        assert task.description.endswith("evaluate ran")
        display(Event("start", "s2", "slam"))
        display(Event("progress", "s2", "slam", done=3, total=10))
        display(Event("end", "s2", "slam", done=3, state="failed"))
        (task,) = [t for t in display.progress.tasks if t.id == display.tasks["s2"]]
        assert task.completed == 3  # a failed stage keeps where it stopped
