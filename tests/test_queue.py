"""Local worker queue: worker planning, and stage skipping by input/config hashes (slow part:
real worker processes on one tiny sequence)."""

import pytest
from cohortfactory import make_dataset, write_cohort

from endomd_batch.batch.cohort import RunOptions, run_cohort
from endomd_batch.batch.ledger import Ledger
from endomd_batch.batch.manifest import load_manifest
from endomd_batch.batch.workers import parse_devices, plan_workers, usable_cores
from endomd_batch.errors import ConfigError
from endomd_batch.job.spec import STAGES


def test_cpu_workers_share_the_cores_and_gpus_get_one_worker_each():
    cores = usable_cores()
    plans = plan_workers(["cpu"], 2)
    assert [p.device for p in plans] == ["cpu", "cpu"]
    assert all(p.threads == max(1, cores // 2) for p in plans)
    assert len({p.name for p in plans}) == 2
    gpus = plan_workers(parse_devices("cuda:0,cuda:1"), None)
    assert [p.device for p in gpus] == ["cuda:0", "cuda:1"]


def test_bad_device_lists_are_config_errors():
    with pytest.raises(ConfigError, match="'gpu0'"):
        parse_devices("cuda:0,gpu0")
    with pytest.raises(ConfigError, match="no device"):
        parse_devices(" , ")


def _outcomes(root, seq):
    with Ledger(root / "ledger.sqlite") as led:
        return {r.stage: (r.state, r.outcome) for r in led.jobs([seq])}


@pytest.mark.slow
def test_stages_rerun_only_when_their_inputs_or_settings_change(tmp_path):
    (seq,) = make_dataset(tmp_path / "data", 1, frames=8)
    m = load_manifest(write_cohort(tmp_path, tmp_path / "data", [seq], extra={"retries": 0}))
    root, out = m.output_root, m.output_root / seq
    opts = RunOptions(workers=1, devices="cpu")

    def run(*overrides):
        (o,) = run_cohort(m, list(overrides), log=lambda s: None, options=opts)
        assert o.ok, o.message
        return _outcomes(root, seq)

    assert set(run().values()) == {("done", "ran")}
    mesh = (out / "mesh.ply").read_bytes()
    traj = (out / "trajectory.txt").stat().st_mtime_ns
    assert set(run().values()) == {("done", "unchanged")}
    # a mesh setting reruns the export and the evaluation, never the SLAM
    got = run("export.voxel_mm=1.5", "export.trunc_mm=5")
    assert got["slam"] == ("done", "unchanged") and got["match"] == ("done", "unchanged")
    assert got["export"] == ("done", "ran") and got["evaluate"] == ("done", "ran")
    assert (out / "mesh.ply").read_bytes() != mesh
    assert (out / "trajectory.txt").stat().st_mtime_ns == traj
    # a deleted output is redone by the stage that wrote it, the rest stays: the refined
    # frames.csv by the hindsight pass, the online one by the SLAM (and what reads it after)
    (out / "frames.csv").unlink()
    got = run("export.voxel_mm=1.5", "export.trunc_mm=5")
    assert got["refine"] == ("done", "ran") and got["slam"] == ("done", "unchanged")
    assert (out / "frames.csv").is_file()
    (out / "online" / "frames.csv").unlink()
    got = run("export.voxel_mm=1.5", "export.trunc_mm=5")
    assert got["slam"] == ("done", "ran") and got["ingest"] == ("done", "unchanged")
    assert got["refine"] == ("done", "ran")
    assert (out / "online" / "frames.csv").is_file()
    # `export` rebuilds the mesh from the saved state alone (no SLAM, no ledger needed)
    from typer.testing import CliRunner

    from endomd_batch.cli.app import app

    before = (out / "mesh.ply").read_bytes()
    slam_outputs = {n: (out / n).read_bytes() for n in ("trajectory.txt", "static_gaussians.ply")}
    r = CliRunner().invoke(app, ["export", str(root), "--set", "export.voxel_mm=2",
                                 "--set", "export.trunc_mm=6"])
    assert r.exit_code == 0, r.output
    assert (out / "mesh.ply").read_bytes() != before
    assert all((out / n).read_bytes() == b for n, b in slam_outputs.items())
    # --restart forgets the records and the SLAM's checkpoints: every stage runs again
    # (with the hindsight pass on, the SLAM's outputs and checkpoints are in online/)
    (out / "online" / "checkpoints").mkdir(exist_ok=True)
    stale = out / "online" / "checkpoints" / "999999.pt"  # newest by name: a resume picks it
    stale.write_bytes(b"x")
    (o,) = run_cohort(m, log=lambda s: None, options=RunOptions(workers=1, devices="cpu",
                                                                 restart=True))
    assert o.ok and set(_outcomes(root, seq).values()) == {("done", "ran")}
    assert not stale.exists()


def test_a_damaged_matcher_cache_is_dropped_and_a_sound_one_kept(tmp_path):
    import h5py
    import numpy as np

    from endomd_batch.job.stages import drop_damaged_cache

    path = tmp_path / "frames.matches.dis-x.h5"
    with h5py.File(path, "w") as f:
        for i in range(20):
            f.create_dataset(f"pairs/{i}-{i + 1}/conf", data=np.linspace(0, 1, 5000))
    assert drop_damaged_cache(path) is False and path.is_file()
    data = bytearray(path.read_bytes())
    path.write_bytes(bytes(data[: len(data) * 3 // 4]))  # killed mid-write: truncated
    assert drop_damaged_cache(path) is True and not path.exists()


def test_partial_files_of_a_killed_attempt_are_swept(tmp_path):
    from endomd_batch.job.stages import sweep_partial_files

    (tmp_path / "checkpoints").mkdir()
    keep = [tmp_path / "mesh.ply", tmp_path / "checkpoints" / "000010.h5"]
    junk = [tmp_path / ".mesh.ply.abc123.part.ply", tmp_path / "checkpoints" / ".x.h5.q.part.h5"]
    for p in keep + junk:
        p.write_bytes(b"x")
    assert sorted(sweep_partial_files(tmp_path)) == sorted(junk)
    assert all(p.is_file() for p in keep) and not any(p.exists() for p in junk)


@pytest.mark.slow
def test_workers_report_their_cpu_time_first_use_loads_and_waiting(tmp_path):
    """What the queue benchmark adds up: one sequence, two workers, so one worker holds every
    job (stages run in order) and the other only waits, then both exit and say so; the export's
    open3d load is reported once, on that job, apart from its CPU time."""
    (seq,) = make_dataset(tmp_path / "data", 1, frames=6)
    m = load_manifest(write_cohort(tmp_path, tmp_path / "data", [seq], extra={"retries": 0}))
    events = []
    (o,) = run_cohort(m, log=lambda s: None, on_event=events.append,
                      options=RunOptions(workers=2, devices="cpu"))
    assert o.ok, o.message
    ready = [e for e in events if e.kind == "ready"]
    exits = {e.worker: e.seconds for e in events if e.kind == "exit"}
    ends = {e.stage: e for e in events if e.kind == "end"}
    assert len(ready) == 2 and all(e.cpu_s > 0 for e in ready)
    assert sorted(exits) == sorted(e.worker for e in ready)
    assert set(ends) == set(STAGES)
    (busy,) = {e.worker for e in ends.values()}  # a sequence's next stage goes to its worker
    (idle,) = set(exits) - {busy}
    jobs_s = sum(e.seconds for e in ends.values())
    assert exits[idle] > 0.5 * jobs_s  # it waited while the other ran the sequence
    assert exits[busy] < 0.5 * exits[idle]
    assert ends["slam"].cpu_s > 0
    assert [s for s, e in ends.items() if e.first_use_s > 0] == ["export"]
    export = ends["export"]
    assert 0 < export.first_use_cpu_s < export.cpu_s and export.first_use_s < export.seconds
