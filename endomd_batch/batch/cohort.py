"""Run the stages of every sequence of a cohort through the ledger; one bad sequence fails alone.

Planning (manifest → one JobSpec per sequence and stage, configs resolved) happens here, in the
process that owns the ledger; the executors (local worker processes or Ray tasks) only run jobs.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from endomd_batch.batch.ledger import FAILED, FINISHED, Ledger
from endomd_batch.batch.manifest import (
    Manifest,
    SequenceEntry,
    output_dir,
    resolve_sequences,
    sequence_dir,
)
from endomd_batch.batch.workers import (
    Event,
    LocalExecutor,
    detect_devices,
    parse_devices,
    plan_workers,
)
from endomd_batch.config import EndoMDConfig, load_config
from endomd_batch.config.loader import deep_merge, parse_set_options
from endomd_batch.errors import ConfigError
from endomd_batch.job.spec import STAGES, JobSpec
from endomd_batch.outputs_contract import LEDGER_NAME

__all__ = ["STAGES", "RunOptions", "SequenceOutcome", "run_cohort"]

DEFAULT_RETRIES = 2


@dataclass(frozen=True)
class RunOptions:
    """How to run a cohort (none of this changes a result, so none of it is in the config)."""

    workers: int | None = None
    devices: str | None = None  # "cpu" or "cuda:0,cuda:1"; None: from the config / auto-detect
    executor: str = "local"  # local | ray
    ray_address: str | None = None
    restart: bool = False
    retries: int | None = None  # None: the manifest's, else DEFAULT_RETRIES
    stale_after_s: float = 60.0
    heartbeat_s: float = 2.0


@dataclass
class SequenceOutcome:
    id: str
    ok: bool
    message: str = ""
    seconds: float = 0.0
    stages: dict[str, str] = field(default_factory=dict)  # stage → "done" / "skipped"
    # "slam redone: <file> missing", this run; and a stage that fell back ("refine failed (…)")
    repairs: list[str] = field(default_factory=list)


def _dotted_to_nested(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """{'mapping.iterations': 3} → {'mapping': {'iterations': 3}} (nested mappings recurse)."""
    out: dict[str, Any] = {}
    for key, val in overrides.items():
        parts = str(key).split(".")
        node: dict[str, Any] = {
            parts[-1]: _dotted_to_nested(val) if isinstance(val, Mapping) else val
        }
        for part in reversed(parts[:-1]):
            node = {part: node}
        out = deep_merge(out, node)
    return out


def sequence_config(
    m: Manifest, entry: SequenceEntry, cli_overrides: list[str] = ()
) -> EndoMDConfig:
    """Manifest config, then cohort overrides, then the sequence's, then the command line's."""
    extra = deep_merge(_dotted_to_nested(m.overrides), _dotted_to_nested(entry.overrides))
    extra = deep_merge(extra, parse_set_options(cli_overrides))
    try:
        return load_config(m.config, extra)
    except ConfigError as exc:
        raise ConfigError(f"sequence {entry.id}: {exc.message}", exc.path or m.source) from None


def synthesize_missing(m: Manifest, log: Callable[[str], None] = print) -> list[str]:
    """Generate the manifest's synthetic sequences that dataset_root does not have yet."""
    made: list[str] = []
    if not m.synthesize:
        return made
    from endomd_batch.data.synth import SynthSpec, generate_sequence

    for entry in m.synthesize:
        if (m.dataset_root / entry.id).is_dir():
            continue
        try:
            spec = SynthSpec.model_validate({"name": entry.id, **entry.options})
        except Exception as exc:  # pydantic ValidationError
            raise ConfigError(f"synthesize {entry.id}: {exc}", m.source) from None
        log(f"generating synthetic sequence {entry.id} ({spec.frames} frames)")
        generate_sequence(m.dataset_root, spec)
        made.append(entry.id)
    return made


def plan(m: Manifest) -> list[SequenceEntry]:
    entries = resolve_sequences(m)
    for e in entries:
        output_dir(m, e)  # raises for ids that would escape the output root
    return entries


def _plan_jobs(m: Manifest, entries: list[SequenceEntry], cli_overrides: list[str], force: bool,
               stages: tuple[str, ...]) -> tuple[list[tuple], dict[str, str], str]:
    """Ledger rows (seq, stage, orders, spec) for every entry; config errors fail their sequence."""
    jobs, failed_now, device = [], {}, None
    for seq_order, e in enumerate(entries):
        out = output_dir(m, e)
        try:
            cfg = sequence_config(m, e, cli_overrides)
            device = device or cfg.device
            config = cfg.model_dump(mode="json")
        except ConfigError as exc:
            failed_now[e.id] = str(exc)
            config = {}
        gt = m.dataset_root / "groundtruth" / e.id
        for stage_order, stage in enumerate(STAGES):
            if stage not in stages:
                continue
            spec = JobSpec(e.id, stage, str(sequence_dir(m, e)), str(out),
                           str(gt) if gt.is_dir() else None,
                           None if e.frames is None else e.frames.model_dump(), config, force)
            jobs.append((e.id, stage, seq_order, stage_order, spec.to_dict()))
    return jobs, failed_now, device or "auto"


def run_cohort(
    m: Manifest,
    cli_overrides: list[str] = (),
    force: bool = False,
    only: list[str] | None = None,
    progress: Callable[[str, str, int, int], None] | None = None,
    log: Callable[[str], None] = print,
    stages: tuple[str, ...] = STAGES,
    options: RunOptions | None = None,
    on_event: Callable[[Event], None] | None = None,
) -> list[SequenceOutcome]:
    """Plan the cohort into the ledger, run its jobs, and summarise each sequence from the ledger."""
    options = options or RunOptions()
    synthesize_missing(m, log)
    entries = plan(m)
    if only:
        unknown = sorted(set(only) - {e.id for e in entries})
        if unknown:
            raise ConfigError(f"--only names sequences not in the cohort: {', '.join(unknown)}", m.source)
        entries = [e for e in entries if e.id in only]
    unknown_stages = sorted(set(stages) - set(STAGES))
    if unknown_stages:
        raise ConfigError(f"unknown stages: {', '.join(unknown_stages)}")
    jobs, failed_now, config_device = _plan_jobs(m, entries, list(cli_overrides),
                                                 force or options.restart, stages)
    retries = options.retries if options.retries is not None else (
        m.retries if m.retries is not None else DEFAULT_RETRIES)
    devices = parse_devices(options.devices) if options.devices else detect_devices(config_device)
    plans = plan_workers(devices, options.workers)
    seq_ids = [e.id for e in entries]
    run_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"

    def handle(ev: Event) -> None:
        if on_event is not None:
            on_event(ev)
        if progress is not None and ev.kind == "progress":
            progress(ev.seq_id, ev.stage, ev.done, ev.total)

    with Ledger(Path(m.output_root) / LEDGER_NAME, options.stale_after_s) as ledger:
        ledger.start_run(run_id, options.executor)
        try:
            # a forced slam job starts over and clears its checkpoints (slam_stage, resume=False)
            ledger.enqueue(run_id, jobs, retries + 1, force=force or options.restart,
                           failed_now=failed_now)
            if options.executor == "ray":
                from endomd_batch.batch.ray_executor import RayExecutor

                RayExecutor(plans, options.ray_address, options.heartbeat_s).run(
                    ledger, run_id, seq_ids, handle)
            elif options.executor == "local":
                LocalExecutor(plans, options.stale_after_s, options.heartbeat_s).run(
                    ledger, run_id, seq_ids, handle)
            else:
                raise ConfigError(f"unknown executor {options.executor!r} (local or ray)")
        finally:
            ledger.finish_run(run_id)
        return summarize(ledger, seq_ids)


def summarize(ledger: Ledger, seq_ids: list[str]) -> list[SequenceOutcome]:
    """One outcome per sequence from its ledger rows: ok iff every stage finished."""
    by_seq: dict[str, SequenceOutcome] = {s: SequenceOutcome(s, ok=True) for s in seq_ids}
    for row in ledger.jobs(seq_ids):
        o = by_seq[row.seq_id]
        o.stages[row.stage] = row.outcome if row.state in FINISHED else row.state
        o.seconds += row.seconds or 0.0
        if row.repair and row.state in FINISHED:
            o.repairs.append(f"{row.stage} {row.repair}")
        if row.outcome == "fallback" and row.note:  # a stage that finished on its stand-in
            o.repairs.append(row.note)
        if row.state not in FINISHED:
            o.ok = False
            if row.state == FAILED and not o.message:
                o.message = f"{row.stage}: {row.error}" if row.error else f"{row.stage} failed"
            elif not o.message:
                o.message = f"{row.stage} {row.state}"
    return list(by_seq.values())
