"""Every command's path arguments fail cleanly (issue 15 item 5): an output that is a folder, a
folder under a file, an output on a read-only filesystem → one line naming the path, exit 2,
before any work and without a traceback."""

import subprocess
import sys
from pathlib import Path

import pytest
from seqfactory import write_plane_sequence

from endomd_batch.cli.main import main
from endomd_batch.config import IngestSettings
from endomd_batch.data.ingest import ingest_sequence


def run_cli(capsys, *args: str) -> tuple[int, list[str]]:
    """The CLI's entry point in this process: (exit code, non-blank stderr lines)."""
    capsys.readouterr()
    old = sys.argv
    sys.argv = ["endomd-batch", *map(str, args)]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = old
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, [ln for ln in err.splitlines() if ln.strip()]


@pytest.fixture
def read_only(tmp_path):
    """A folder on a read-only tmpfs that holds a sequence output, a cohort root and a file."""
    mnt = tmp_path / "ro"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'not permitted'})")
    try:
        seq_out = mnt / "cohort" / "s0"
        seq_out.mkdir(parents=True)
        (seq_out / "trajectory.txt").write_text("0 0 0 0 0 0 0 1\n")
        (seq_out / "static_gaussians.ply").write_bytes(b"ply\n")
        r = subprocess.run(["mount", "-o", "remount,ro", str(mnt)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot remount read-only ({r.stderr.strip()})")
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("store")
    seq = write_plane_sequence(root / "data", n=3)
    ingest_sequence(seq, root / "frames.h5", IngestSettings(width_px=40, height_px=32))
    return root / "frames.h5"


def test_ingest_into_a_folder_a_file_or_a_read_only_place(capsys, tmp_path, read_only):
    seq = write_plane_sequence(tmp_path / "data", n=3)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code, lines = run_cli(capsys, "ingest", seq, out_dir)
    assert code == 2 and lines == [f"error: {out_dir}: is a folder, but the frame store is a "
                                   f"file path (e.g. {out_dir / 'frames.h5'})"]
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    code, lines = run_cli(capsys, "ingest", seq, a_file / "sub" / "s.h5")
    assert code == 2 and len(lines) == 1 and "it is a file" in lines[0]
    assert lines[0].startswith(f"error: {a_file / 'sub' / 's.h5'}: ")
    code, lines = run_cli(capsys, "ingest", seq, read_only / "new" / "s.h5")
    assert code == 2 and len(lines) == 1
    assert lines[0].startswith(f"error: {read_only / 'new' / 's.h5'}: ")
    assert "Read-only file system" in lines[0]
    assert not list(tmp_path.rglob(".endomd-write-probe.*"))


def test_slam_output_folder_that_is_a_file_or_read_only(capsys, tmp_path, store, read_only):
    a_file = tmp_path / "out.txt"
    a_file.write_text("x")
    code, lines = run_cli(capsys, "slam", store, a_file)
    assert code == 2 and lines == [f"error: {a_file}: is a file, but the output folder is a folder"]
    code, lines = run_cli(capsys, "slam", store, read_only / "run")
    assert code == 2 and len(lines) == 1 and "Read-only file system" in lines[0]
    assert lines[0].startswith(f"error: {read_only / 'run'}: ")


def test_synth_evaluate_report_export_on_a_read_only_filesystem(capsys, read_only):
    cohort = read_only / "cohort"
    for args, named in [
        (("synth", read_only / "data", "--frames", "2", "--flushes", "0"), read_only / "data"),
        (("evaluate", cohort), cohort / "s0" / "metrics.json"),
        (("evaluate", cohort / "s0"), cohort / "s0" / "metrics.json"),
        (("report", cohort), cohort / "report"),
        (("export", cohort), cohort / "s0" / "mesh.ply"),
    ]:
        code, lines = run_cli(capsys, *args)
        assert code == 2 and len(lines) == 1, (args, lines)
        assert lines[0].startswith(f"error: {named}: ") and "Read-only file system" in lines[0]


def test_an_os_error_on_a_path_past_the_checks_is_still_one_line(capsys, tmp_path):
    # synth's checks pass (the root is writable), but groundtruth/ is taken by a file: the
    # mkdir's FileExistsError reaches the CLI's error boundary
    (tmp_path / "groundtruth").write_text("x")
    code, lines = run_cli(capsys, "synth", tmp_path, "--name", "s", "--frames", "2", "--flushes",
                          "0", "--width", "40", "--height", "32")
    assert code == 2 and lines == [f"error: {tmp_path / 'groundtruth'}: File exists"]
