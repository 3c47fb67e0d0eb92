"""Ray executor (optional extra `cluster`): the cohort's jobs as Ray tasks.

The driver (the `process` command) is the only writer of the ledger — SQLite must not be written
from several hosts over a network file system. It claims a job, submits it as a task (one GPU, or
the CPU threads of a worker slot) and records the result the task returns; tasks write only into
their own sequence folder. Ray's own task retries are off: the ledger's attempts count retries, so
a job that kills its Ray worker is retried and finally failed exactly like a local one.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from dataclasses import asdict

from endomd_batch.batch.ledger import WorkerId
from endomd_batch.batch.workers import (
    POLL_S,
    Event,
    WorkerPlan,
    record_result,
    set_thread_count,
)
from endomd_batch.errors import EndoMDError
from endomd_batch.job.spec import JobResult, JobSpec
from endomd_batch.job.stages import execute


def _task(spec: dict, device: str, recorded: dict, threads: int) -> dict:
    """Runs inside a Ray worker process: one job, its result as a plain dict."""
    set_thread_count(threads)  # as the local workers do, so both give the same results
    if device.startswith("cuda"):
        device = "cuda"  # Ray sets CUDA_VISIBLE_DEVICES to the GPU it granted
    return asdict(execute(JobSpec.from_dict(spec), device, recorded))


def _import_ray():
    try:
        import ray
    except ImportError:
        raise EndoMDError("the Ray executor needs Ray: pip install 'endomd-batch[cluster]'") from None
    return ray


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on an unreachable `host:port` / `ray://host:port` (ray.init would retry for
    minutes); 'auto' and other forms are left to Ray."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise EndoMDError(f"cannot reach Ray at {address} ({exc.strerror or exc})") from None


class RayExecutor:
    def __init__(self, plans: list[WorkerPlan], address: str | None = None,
                 heartbeat_s: float = 2.0):
        self.plans = plans
        self.address = address
        self.heartbeat_s = heartbeat_s

    def _init(self, ray) -> bool:
        """Connect (or start a local Ray for this run); returns whether we must shut it down."""
        if ray.is_initialized():
            return False
        kwargs = {"include_dashboard": False, "log_to_driver": False}
        if self.address is None:
            # a private local instance for this run, bound to localhost
            kwargs.update(num_cpus=sum(p.threads for p in self.plans if p.device == "cpu") or None,
                          _node_ip_address="127.0.0.1")
        if self.address is not None:
            check_reachable(self.address)
        try:
            ray.init(address=self.address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise EndoMDError(f"cannot start or reach Ray at {self.address or 'localhost'}: "
                              f"{str(exc).splitlines()[0]}") from None
        return True

    def run(self, ledger, run_id: str, seq_ids: list[str],
            on_event: Callable[[Event], None]) -> None:
        ray = _import_ray()
        shutdown = self._init(ray)
        host, pid = socket.gethostname(), os.getpid()
        # one ledger identity per slot: a slot holds one job at a time
        slots = [(plan, WorkerId(f"ray-{plan.name}-{pid}", plan.device, pid, host))
                 for plan in self.plans]
        remotes = {}
        for plan, _ in slots:
            opts = {"max_retries": 0, "num_cpus": plan.threads}
            if plan.device != "cpu":
                opts.update(num_gpus=1, num_cpus=1)
            remotes[plan.name] = ray.remote(_task).options(**opts)
        inflight: dict = {}  # ObjectRef → (claim, slot)
        free = list(slots)
        last_hb = time.monotonic()
        try:
            while True:
                while free:
                    plan, wid = free[0]
                    claim = ledger.claim(wid, seq_ids)
                    if claim is None:
                        break
                    free.pop(0)
                    ref = remotes[plan.name].remote(
                        claim.spec, plan.device, claim.recorded, plan.threads)
                    inflight[ref] = (claim, (plan, wid))
                    on_event(Event("start", claim.seq_id, claim.stage, worker=wid.name))
                # heartbeat first: a run that only waits on jobs another command holds must
                # still look alive to that command
                if time.monotonic() - last_hb > self.heartbeat_s:
                    for _claim, (_plan, wid) in inflight.values():
                        ledger.heartbeat(wid)
                    ledger.heartbeat_run(run_id)
                    last_hb = time.monotonic()
                if not inflight:
                    if not ledger.has_open_jobs(seq_ids):
                        break
                    time.sleep(POLL_S)  # jobs held by another `process` command
                    continue
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=POLL_S)
                for ref in ready:
                    claim, slot = inflight.pop(ref)
                    free.append(slot)
                    self._record(ray, ledger, ref, claim, slot[1], on_event)
        finally:
            for ref in inflight:
                ray.cancel(ref, force=True)
            if shutdown:
                ray.shutdown()

    @staticmethod
    def _record(ray, ledger, ref, claim, wid, on_event) -> None:
        try:
            res = JobResult(**ray.get(ref))
        except ray.exceptions.RayError as exc:  # the task's worker died, or Ray failed it
            msg = str(exc).strip().splitlines()
            res = JobResult(claim.seq_id, claim.stage, "failed", "error", 0.0,
                            note=f"Ray task failed: {type(exc).__name__}: {msg[0] if msg else ''}")
        on_event(record_result(ledger, claim, wid, res))
