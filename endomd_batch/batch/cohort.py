"""Run the stages of every sequence of a cohort; one bad sequence fails alone."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from endomd_batch.atomic import write_text_atomic
from endomd_batch.batch.manifest import (
    Manifest,
    SequenceEntry,
    output_dir,
    resolve_sequences,
    sequence_dir,
)
from endomd_batch.batch.slam_stage import run_slam_stage
from endomd_batch.config import EndoMDConfig, config_to_yaml, load_config
from endomd_batch.config.loader import deep_merge, parse_set_options
from endomd_batch.data.ingest import FrameRange, ingest_sequence
from endomd_batch.errors import ConfigError, EndoMDError

FRAME_STORE_NAME = "frames.h5"
STAGES = ("ingest", "slam")


@dataclass
class SequenceOutcome:
    id: str
    ok: bool
    message: str = ""
    seconds: float = 0.0
    stages: dict[str, str] = field(default_factory=dict)  # stage → "done" / "skipped"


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


def process_sequence(
    m: Manifest,
    entry: SequenceEntry,
    cli_overrides: list[str] = (),
    force: bool = False,
    progress: Callable[[str, str, int, int], None] | None = None,
    stages: tuple[str, ...] = STAGES,
) -> SequenceOutcome:
    t0 = time.perf_counter()
    outcome = SequenceOutcome(entry.id, ok=False)
    try:
        cfg = sequence_config(m, entry, cli_overrides)
        out = output_dir(m, entry)
        frames = None
        if entry.frames is not None:
            frames = FrameRange(entry.frames.start, entry.frames.stop, entry.frames.stride)
        res = ingest_sequence(
            sequence_dir(m, entry),
            out / FRAME_STORE_NAME,
            cfg.ingest,
            frames=frames,
            sequence_id=entry.id,
            force=force,
            progress=(lambda d, n: progress(entry.id, "ingest", d, n)) if progress else None,
        )
        outcome.stages["ingest"] = "skipped" if res.skipped else "done"
        write_text_atomic(out / "config.yaml", config_to_yaml(cfg))
        if "slam" in stages:
            run_slam_stage(
                out / FRAME_STORE_NAME, out, cfg,
                progress=(lambda d, n, log: progress(entry.id, "slam", d, n)) if progress else None,
            )
            outcome.stages["slam"] = "done"
        outcome.ok = True
    except EndoMDError as exc:
        outcome.message = str(exc)
    outcome.seconds = time.perf_counter() - t0
    return outcome


def plan(m: Manifest) -> list[SequenceEntry]:
    entries = resolve_sequences(m)
    for e in entries:
        output_dir(m, e)  # raises for ids that would escape the output root
    return entries


def run_cohort(
    m: Manifest,
    cli_overrides: list[str] = (),
    force: bool = False,
    only: list[str] | None = None,
    progress: Callable[[str, str, int, int], None] | None = None,
    log: Callable[[str], None] = print,
    stages: tuple[str, ...] = STAGES,
) -> list[SequenceOutcome]:
    synthesize_missing(m, log)
    entries = plan(m)
    if only:
        unknown = sorted(set(only) - {e.id for e in entries})
        if unknown:
            raise ConfigError(f"--only names sequences not in the cohort: {', '.join(unknown)}", m.source)
        entries = [e for e in entries if e.id in only]
    Path(m.output_root).mkdir(parents=True, exist_ok=True)
    return [process_sequence(m, e, cli_overrides, force, progress, stages) for e in entries]
