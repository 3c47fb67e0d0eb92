"""Local worker queue: one process per device (GPU) or `--workers N` processes on the CPU.

Each worker pulls the next ready job from the ledger (transactional claim), runs it, records the
outcome and pulls again until nothing of its cohort is left open. Workers are *spawned*, not
forked (a fork of a process that loaded torch/OpenMP can deadlock), and each sets its own thread
count before torch loads: on the CPU cores/N threads each, so N workers share the cores instead of
oversubscribing them. Live progress goes to the parent through a queue; the ledger holds the state.

A worker that dies (SIGKILL, OOM) leaves its job `running` with a dead pid: the next claim puts it
back to pending (its attempt counted), and the parent starts a replacement worker.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from endomd_batch.batch.ledger import Ledger, WorkerId
from endomd_batch.errors import ConfigError, EndoMDError
from endomd_batch.export.open3d_core import load_times as open3d_load_times
from endomd_batch.job.records import OutputRecord
from endomd_batch.job.spec import STAGES, JobSpec
from endomd_batch.job.stages import execute

POLL_S = 0.25
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class WorkerPlan:
    name: str
    device: str
    threads: int


@dataclass(frozen=True)
class Event:
    """What the executors tell the display: kind = ready | start | progress | end | exit | died
    | fatal.

    For the orchestration-overhead benchmark: `ledger_s`, the worker's time in ledger calls for
    this job (claim + record); `cpu_s`, the worker process's CPU time in the job (on `ready`: its
    CPU time since it started); `first_use_s` / `first_use_cpu_s`, the part of the job's time /
    CPU time spent in a once-per-process load (open3d, at the first export), so the benchmark
    can tell per-worker fixed costs from per-job ones. On `ready`, `seconds` is the worker's start-up time; on
    `exit`, the time it waited for a job another worker held (nothing of its own was ready)."""

    kind: str
    seq_id: str | None = None
    stage: str | None = None
    done: int = 0
    total: int | None = None
    state: str | None = None
    outcome: str | None = None
    seconds: float = 0.0
    note: str | None = None
    worker: str | None = None
    ledger_s: float = 0.0
    cpu_s: float = 0.0
    first_use_s: float = 0.0
    first_use_cpu_s: float = 0.0


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def parse_devices(text: str) -> list[str]:
    devs = [d.strip() for d in text.split(",") if d.strip()]
    for d in devs:
        if d not in ("cpu", "cuda") and not (d.startswith("cuda:") and d[5:].isdigit()):
            raise ConfigError(f"--devices {text!r}: {d!r} is not cpu, cuda or cuda:N")
    if not devs:
        raise ConfigError(f"--devices {text!r}: no device named")
    return devs


def detect_devices(config_device: str = "auto") -> list[str]:
    """Every visible GPU (cuda:0, cuda:1, …) when the config allows it, else the CPU."""
    if config_device == "cpu":
        return ["cpu"]
    if config_device.startswith("cuda:"):
        return [config_device]
    import torch

    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    return [f"cuda:{i}" for i in range(n)] or ["cpu"]


def plan_workers(devices: list[str], workers: int | None) -> list[WorkerPlan]:
    """One worker per GPU; `workers` CPU workers (default 1), each with cores/N torch threads."""
    plans = []
    cores = usable_cores()
    for dev in devices:
        if dev == "cpu":
            n = workers or 1
            threads = max(1, cores // n)
            plans += [WorkerPlan(f"cpu{i}", "cpu", threads) for i in range(n)]
        else:
            # GPU work still needs a CPU thread or two (matching, PLY, TSDF)
            plans.append(WorkerPlan(dev.replace(":", ""), dev, max(1, cores // len(devices))))
    return plans


def set_thread_count(threads: int) -> None:
    """Before torch is imported (OpenMP reads the environment once)."""
    for var in _THREAD_VARS:
        os.environ[var] = str(threads)
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def record_result(ledger, claim, wid, res, ledger_s: float = 0.0, cpu_s: float = 0.0,
                  first_use: tuple[float, float] = (0.0, 0.0)) -> Event:
    """Write a job's result to the ledger (failed → retry or fail); the `end` event for it."""
    t0 = time.perf_counter()
    if res.state == "failed":
        state = ledger.fail(claim, wid, res.note or "failed", res.seconds)
    else:
        state = res.state
        outputs = None if res.outputs is None else [OutputRecord.from_dict(o)
                                                    for o in res.outputs]
        ledger.finish(claim, wid, res.state, res.outcome, res.seconds, res.input_hash,
                      res.config_hash, res.n_frames, res.note, outputs, res.repair)
    return Event("end", claim.seq_id, claim.stage, state=state, outcome=res.outcome,
                 seconds=res.seconds, note=res.note, worker=wid.name, done=res.n_frames or 0,
                 ledger_s=ledger_s + time.perf_counter() - t0, cpu_s=cpu_s,
                 first_use_s=first_use[0], first_use_cpu_s=first_use[1])


def _watch(ledger_path: Path, wid, stale_after_s: float, heartbeat_s: float,
           parent_pid: int, stop: threading.Event) -> None:
    """Heartbeat the held job; exit at once when the parent is gone (no orphan workers)."""
    led = Ledger(ledger_path, stale_after_s)  # a connection of this thread's own
    while not stop.wait(heartbeat_s):
        if os.getppid() != parent_pid:
            os._exit(3)
        try:
            led.heartbeat(wid)
        except EndoMDError:
            pass  # a busy or full disk: the claim loop reports it


def worker_main(ledger_path: str, seq_ids: list[str], plan: WorkerPlan, events,
                stale_after_s: float, heartbeat_s: float, parent_pid: int,
                spawned_at: float) -> None:
    """The body of one worker process."""
    set_thread_count(plan.threads)

    path = Path(ledger_path)
    wid = WorkerId.this_process(f"{plan.name}-{os.getpid()}", plan.device)
    stop = threading.Event()
    threading.Thread(target=_watch, args=(path, wid, stale_after_s, heartbeat_s, parent_pid,
                                          stop), daemon=True).start()
    try:
        ledger = Ledger(path, stale_after_s)
        events.put(Event("ready", seconds=time.time() - spawned_at, worker=wid.name,
                         cpu_s=time.process_time()))
        last, waited, wait_from = None, 0.0, None
        while True:
            t_claim = time.perf_counter()
            claim = ledger.claim(wid, seq_ids, prefer=last)
            t_claim = time.perf_counter() - t_claim
            if claim is None:
                wait_from = wait_from or time.perf_counter()
                if not ledger.has_open_jobs(seq_ids):
                    break
                time.sleep(POLL_S)  # the next stage waits on a job another worker holds
                continue
            if wait_from is not None:
                waited, wait_from = waited + time.perf_counter() - wait_from, None
            last = claim.seq_id
            events.put(Event("start", claim.seq_id, claim.stage, worker=wid.name))

            def progress(done, total, _c=claim):
                events.put(Event("progress", _c.seq_id, _c.stage, done, total, worker=wid.name))

            spec = JobSpec.from_dict(claim.spec)
            cpu0, loaded0 = time.process_time(), open3d_load_times()
            res = execute(spec, plan.device, claim.recorded, progress)
            loaded = tuple(b - a for a, b in zip(loaded0, open3d_load_times()))
            events.put(record_result(ledger, claim, wid, res, t_claim, time.process_time() - cpu0,
                                     loaded))
        if wait_from is not None:
            waited += time.perf_counter() - wait_from
        events.put(Event("exit", seconds=waited, worker=wid.name))
    except EndoMDError as exc:  # the ledger itself failed (disk full, unwritable): stop all
        events.put(Event("fatal", note=str(exc), worker=wid.name))
        raise SystemExit(4) from None
    finally:
        stop.set()


def _drain(events, wait_s: float) -> list[Event]:
    """The events waiting in the queue (blocking up to wait_s for the first)."""
    out = []
    try:
        out.append(events.get(timeout=wait_s) if wait_s > 0 else events.get_nowait())
        while True:
            out.append(events.get_nowait())
    except (queue_mod.Empty, OSError, ValueError, EOFError):
        pass
    return out


class LocalExecutor:
    """Runs worker processes until every job of the cohort is finished or failed."""

    def __init__(self, plans: list[WorkerPlan], stale_after_s: float = 60.0,
                 heartbeat_s: float = 2.0):
        self.plans = plans
        self.stale_after_s = stale_after_s
        self.heartbeat_s = heartbeat_s

    def run(self, ledger, run_id: str, seq_ids: list[str],
            on_event: Callable[[Event], None]) -> None:
        ctx = mp.get_context("spawn")
        events = ctx.Queue()
        parent = os.getpid()

        def start(plan: WorkerPlan):
            p = ctx.Process(target=worker_main, name=f"endomd-{plan.name}",
                            args=(str(ledger.path), seq_ids, plan, events, self.stale_after_s,
                                  self.heartbeat_s, parent, time.time()), daemon=False)
            p.start()
            return p

        # a crash loop cannot go on for ever: each death costs the held job an attempt, and
        # this caps deaths between jobs
        cap = 2 * len(seq_ids) * len(STAGES) + len(self.plans)
        procs = [(plan, start(plan)) for plan in self.plans]
        fatal: str | None = None
        respawns, last_hb = 0, time.monotonic()
        try:
            while procs:
                for ev in _drain(events, POLL_S):
                    if ev.kind == "fatal":
                        fatal = fatal or ev.note
                    on_event(ev)
                alive = []
                for plan, p in procs:
                    if p.is_alive():
                        alive.append((plan, p))
                        continue
                    p.join()
                    if p.exitcode == 0:
                        continue
                    ledger.requeue_dead()  # its job goes back to pending (attempt counted)
                    on_event(Event("died", worker=f"{plan.name}-{p.pid}",
                                   note=f"exit code {p.exitcode}"))
                    if fatal is None and respawns < cap and ledger.has_open_jobs(seq_ids):
                        respawns += 1
                        alive.append((plan, start(plan)))
                procs = alive
                if time.monotonic() - last_hb > self.heartbeat_s:
                    ledger.heartbeat_run(run_id)
                    last_hb = time.monotonic()
        finally:
            for _plan, p in procs:  # interrupted (Ctrl-C, error): leave no worker behind
                if p.is_alive():
                    p.terminate()
                    p.join(5)
            for ev in _drain(events, 0.0):
                on_event(ev)
        if fatal is not None:
            raise EndoMDError(fatal)
