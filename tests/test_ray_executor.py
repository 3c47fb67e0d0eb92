"""The Ray executor on a local Ray: the same cohort gives the local executor's outputs, the
ledger is written by the driver only, and a bad sequence fails alone (slow)."""

import os

import pytest
from cohortfactory import assert_same_outputs, make_dataset, write_cohort
from faultkit import ray_task_pids

from endomd_batch.batch.cohort import RunOptions, run_cohort
from endomd_batch.batch.ledger import Ledger
from endomd_batch.job.spec import STAGES

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    # one small instance for the module: start-up costs seconds and ~0.7 GB of helpers
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_and_local_executors_give_the_same_outputs(tmp_path, ray_local):
    ids = make_dataset(tmp_path / "data", 2, frames=8)
    opts = RunOptions(workers=2, devices="cpu")
    local = run_cohort(_load(write_cohort(tmp_path, tmp_path / "data", ids, out="local")),
                       log=lambda s: None, options=opts)
    assert all(o.ok for o in local), [o.message for o in local]
    m = _load(write_cohort(tmp_path, tmp_path / "data", ids + ["missing"], out="ray"))
    res = {o.id: o for o in run_cohort(m, log=lambda s: None,
                                       options=RunOptions(workers=2, devices="cpu",
                                                          executor="ray"))}
    assert all(res[i].ok for i in ids), [res[i].message for i in ids]
    assert not res["missing"].ok and "not found" in res["missing"].message
    for i in ids:
        assert_same_outputs(tmp_path / "local" / i, tmp_path / "ray" / i)
    with Ledger(tmp_path / "ray" / "ledger.sqlite") as led:
        rows = [r for r in led.jobs() if r.worker]
        claims = led.events("claimed")
    # every job was claimed and recorded by this driver process, under Ray slot names
    assert rows and all(r.worker.startswith("ray-cpu") for r in rows)
    assert all(r.worker.endswith(f"-{os.getpid()}") for r in rows)
    # every job of both sequences once each, the missing sequence's ingest three times
    assert len(claims) == 2 * len(STAGES) + 3


def _load(path):
    from endomd_batch.batch.manifest import load_manifest

    return load_manifest(path)


def test_an_unreachable_ray_address_is_a_one_line_error_at_once():
    import socket
    import time

    from endomd_batch.batch.ray_executor import check_reachable
    from endomd_batch.errors import EndoMDError

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port nobody listens on
    t0 = time.monotonic()
    with pytest.raises(EndoMDError, match=f"cannot reach Ray at 127.0.0.1:{port}"):
        check_reachable(f"127.0.0.1:{port}")
    assert time.monotonic() - t0 < 5


def test_a_ray_worker_killed_mid_job_is_retried_and_the_cohort_completes(tmp_path, ray_local):
    import random
    import signal
    import threading
    import time

    from faultkit import running_jobs

    ids = make_dataset(tmp_path / "data", 1, frames=8)
    local = run_cohort(_load(write_cohort(tmp_path, tmp_path / "data", ids, out="local")),
                       log=lambda s: None, options=RunOptions(workers=2, devices="cpu"))
    assert all(o.ok for o in local)
    root = tmp_path / "ray"
    killed: list[int] = []
    stop = threading.Event()

    def killer():  # the Ray worker running the SLAM job, a moment into it
        rng = random.Random(7)
        while not stop.is_set() and not killed:
            if any(j[1] == "slam" for j in running_jobs(root)):
                time.sleep(rng.uniform(0.2, 1.0))
                tasks = ray_task_pids(os.getpid())
                if tasks:
                    os.kill(tasks[0], signal.SIGKILL)
                    killed.append(tasks[0])
            time.sleep(0.02)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        res = run_cohort(_load(write_cohort(tmp_path, tmp_path / "data", ids, out="ray")),
                         log=lambda s: None,
                         options=RunOptions(workers=2, devices="cpu", executor="ray"))
    finally:
        stop.set()
        thread.join(5)
    assert killed, "no Ray task was seen running the SLAM"
    assert all(o.ok for o in res), [o.message for o in res]
    with Ledger(root / "ledger.sqlite") as led:
        retries = led.events("retry")
        slam = next(r for r in led.jobs() if r.stage == "slam")
    assert len(retries) == 1 and "Ray task failed" in retries[0]["detail"], \
        [dict(r) for r in retries]
    assert slam.state == "done" and slam.attempts == 2
    assert_same_outputs(tmp_path / "local" / ids[0], root / ids[0])
