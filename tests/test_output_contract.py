"""One answer to "is this a sequence output folder" (the SLAM's trajectory.txt) for export,
evaluate, report and summary, and the export job with the mesh disabled records no mesh."""

import json

import pytest
from seqfactory import write_plane_sequence
from typer.testing import CliRunner

from endomd_batch.cli.app import app
from endomd_batch.config import IngestSettings, load_config
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.errors import InputError
from endomd_batch.evaluate.summary import sequence_dirs
from endomd_batch.job.spec import JobSpec
from endomd_batch.job.stages import execute
from endomd_batch.outputs_contract import SequenceOutputs, sequence_output_dirs


def _root(tmp_path):
    root = tmp_path / "out"
    (root / "a").mkdir(parents=True)
    SequenceOutputs(root / "a").trajectory.write_text("")
    (root / "b").mkdir()  # frames.csv alone: no run wrote a trajectory here
    SequenceOutputs(root / "b").frames_csv.write_text("frame\n")
    (root / "c").mkdir()
    SequenceOutputs(root / "c").metrics.write_text(json.dumps({"sequence": "c"}))
    return root


def test_sequence_output_folders_are_those_with_a_trajectory(tmp_path):
    root = _root(tmp_path)
    assert sequence_output_dirs(root) == [root / "a"]
    assert sequence_output_dirs(root / "a") == [root / "a"]
    assert sequence_output_dirs(root / "b") == [] and sequence_output_dirs(root / "nothing") == []
    assert sequence_dirs(root) == [root / "c"]  # the summary: the evaluated ones


@pytest.mark.parametrize("command", ["evaluate", "export"])
def test_evaluate_and_export_refuse_a_folder_without_sequence_outputs(tmp_path, command):
    root = _root(tmp_path)
    r = CliRunner().invoke(app, [command, str(root / "b")])
    assert isinstance(r.exception, InputError) and "no sequence output" in str(r.exception)
    assert "trajectory.txt" in str(r.exception)


def test_export_with_the_mesh_disabled_leaves_no_stale_mesh_on_record(tmp_path):
    seq = write_plane_sequence(tmp_path / "data", n=3)
    outs = SequenceOutputs(tmp_path / "out" / "s")
    ingest_sequence(seq, outs.frame_store, IngestSettings(width_px=60, height_px=48))
    outs.mesh.write_bytes(b"ply\nof an earlier export\n")
    cfg = load_config(None, ["export.mesh=false"]).model_dump(mode="json")
    res = execute(JobSpec("s", "export", str(seq), str(outs.root), None, None, cfg), "cpu")
    assert res.state == "done", res.note
    assert res.outputs == [] and not outs.mesh.exists()
    assert "removed the mesh.ply of an earlier export" in res.note


def test_export_over_a_cohort_root_reports_each_damaged_folder_and_goes_on(tmp_path):
    """A folder whose config.yaml is gone and one whose frame store is gone: each gets its own
    error line (before, the first stopped the command and the second was never looked at)."""
    import subprocess
    import sys

    from endomd_batch.config import config_to_yaml

    root = tmp_path / "out"
    for name in ("a", "b"):
        (root / name).mkdir(parents=True)
        SequenceOutputs(root / name).trajectory.write_text("")
    SequenceOutputs(root / "b").config.write_text(config_to_yaml(load_config(None)))
    r = subprocess.run([sys.executable, "-m", "endomd_batch", "export", str(root)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert "Traceback" not in r.stderr and len(lines) == 2, lines
    assert lines[0].startswith("error: a: ") and "config.yaml" in lines[0]
    assert lines[1].startswith("error: b: ") and "frames.h5: frame store not found" in lines[1]
