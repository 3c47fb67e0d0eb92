"""Which config sections each stage's result depends on, in one table beside the output contract:
the stages' skip tests (the ledger's config hash) and the checkpoints derive their config hashes
from it through `stage_config_hash`. Near a leaf: it imports only `fingerprints` (and the matcher
registry, lazily, for the match stage's key).

The hash values are those the stages computed before the table existed, so the ledgers of
existing cohorts still find their jobs unchanged; `tests/test_stage_config.py` checks that.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from endomd_batch.fingerprints import hash_json, ingest_content_settings

# the SLAM's result: the top-level seed and every section but the device name (cuda:0 and cuda:1
# give the same result), the later stages' export and evaluation, and how often it checkpoints.
# Of refine only whether it runs (the SLAM's outputs then go to online/). ingest is in because
# the hash was "everything but those" when it was added: taking it out would change every
# existing ledger's slam hash, and so rerun every cohort's SLAM. coverage (a later stage) is not
_SLAM = ("seed", "ingest", "matching", "tracking", "gate", "memory", "mapping", "decomposition",
         "render", "field", "densify", "prune", "refine")

STAGE_CONFIG_SECTIONS: dict[str, tuple[str, ...]] = {
    "ingest": ("ingest",),  # with the job's frame range, which is no config section
    "match": ("matching",),
    "slam": _SLAM,
    "refine": _SLAM,  # and its own section whole, not only whether it runs
    "export": ("export", "render"),
    "coverage": ("coverage",),
    # the metrics take settings of nearly every stage (ablation switches, the renderer, …)
    "evaluate": ("seed", "ingest", "matching", "tracking", "gate", "memory", "mapping",
                 "decomposition", "checkpoint", "refine", "render", "field", "densify", "prune",
                 "evaluation", "export", "coverage"),
    # a SLAM checkpoint: the slam stage's sections, but render.backend (see _slam_checkpoint)
    "slam checkpoint": _SLAM,
}

# the config's keys no stage's hash reads: the device name
NO_STAGE_READS = ("device",)


def stage_sections(stage: str, config: dict[str, Any]) -> dict[str, Any]:
    """The sections of a resolved config (model_dump, json mode) that `stage` reads."""
    return {k: config[k] for k in STAGE_CONFIG_SECTIONS[stage] if k in config}


def _plain(sections: dict[str, Any], frames: dict | None) -> str:
    return hash_json(sections)


def _ingest(sections: dict[str, Any], frames: dict | None) -> str:
    # the thread count changes how fast a store is written, not what it holds
    return hash_json({"ingest": ingest_content_settings(sections["ingest"]), "frames": frames})


def _match(sections: dict[str, Any], frames: dict | None) -> str:
    # the matcher's identity, which also names its cache file: its name and the settings its
    # outputs depend on (a plug-in decides those)
    from endomd_batch.matching.base import matcher_key
    from endomd_batch.matching.registry import build_matcher
    from endomd_batch.matching.settings import MatchingSettings

    return matcher_key(build_matcher(MatchingSettings.model_validate(sections["matching"])))


def _slam(sections: dict[str, Any], frames: dict | None) -> str:
    refine = sections.pop("refine", {})
    if refine.get("enabled"):  # off: the hash is what it was before the hindsight pass existed
        sections["refine"] = {"enabled": True}
    return hash_json(sections)


def _slam_checkpoint(sections: dict[str, Any], frames: dict | None) -> str:
    # a checkpoint records the backend that ran, resolved for its device, and is compared on
    # that instead: `auto` and the backend it resolves to resume each other's checkpoints
    render = {k: v for k, v in sections.get("render", {}).items() if k != "backend"}
    return _slam({**sections, "render": render}, frames)


_SHAPES: dict[str, Callable[[dict[str, Any], dict | None], str]] = {
    "ingest": _ingest, "match": _match, "slam": _slam, "refine": _plain, "export": _plain,
    "coverage": _plain, "evaluate": _plain, "slam checkpoint": _slam_checkpoint}


def stage_config_hash(stage: str, config: dict[str, Any], frames: dict | None = None) -> str:
    """The config hash of `stage` (a key of STAGE_CONFIG_SECTIONS) for a resolved config
    (model_dump, json mode); `frames`: the ingest job's frame range."""
    return _SHAPES[stage](stage_sections(stage, config), frames)
