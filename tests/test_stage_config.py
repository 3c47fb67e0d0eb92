"""The one table of config sections per stage gives every stage and checkpoint the config hash it
had before the table (so existing ledgers still find their jobs unchanged), and names every
section of the config."""

import hashlib
import json
from pathlib import Path

import pytest

from endomd_batch.config import EndoMDConfig, load_config
from endomd_batch.matching.base import matcher_key
from endomd_batch.matching.registry import build_matcher
from endomd_batch.stage_config import NO_STAGE_READS, STAGE_CONFIG_SECTIONS, stage_config_hash

REPO = Path(__file__).resolve().parents[1]


# --- the hashes as stages.py, fingerprints.py and checkpoints.py computed them before the table
def _old_hash_json(obj):
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


# "coverage" too: the section came with the coverage stage, after the SLAM and the hindsight
# pass; their hashes are those of a config without it (what existing ledgers recorded)
_OLD_SLAM_NEUTRAL_SECTIONS = ("device", "export", "evaluation", "checkpoint", "coverage")


def _old_ingest(ingest, frames):
    ingest = {**ingest, **{k: v for k, v in {"workers": 0}.items() if k in ingest}}
    return _old_hash_json({"ingest": ingest, "frames": frames})


def _old_slam(config):
    kept = {k: v for k, v in config.items() if k not in _OLD_SLAM_NEUTRAL_SECTIONS + ("refine",)}
    if config.get("refine", {}).get("enabled"):
        kept["refine"] = {"enabled": True}
    return _old_hash_json(kept)


def _old_refine(config):
    return _old_hash_json({k: v for k, v in config.items() if k not in _OLD_SLAM_NEUTRAL_SECTIONS})


def _old_checkpoint(config):
    render = {k: v for k, v in config.get("render", {}).items() if k != "backend"}
    return _old_slam({**config, "render": render})


def _old_hashes(config: dict, frames) -> dict[str, str]:
    return {
        "ingest": _old_ingest(config["ingest"], frames),
        "match": matcher_key(build_matcher(EndoMDConfig.model_validate(config).matching)),
        "slam": _old_slam(config),
        "refine": _old_refine(config),
        "export": _old_hash_json({"export": config["export"], "render": config["render"]}),
        "coverage": _old_hash_json({"coverage": config["coverage"]}),
        "evaluate": _old_hash_json({k: v for k, v in config.items() if k != "device"}),
        "slam checkpoint": _old_checkpoint(config),
    }


CONFIGS = {
    "default": (None, []),
    "cpu.yaml": (REPO / "configs" / "cpu.yaml", []),
    "paper.yaml": (REPO / "configs" / "paper.yaml", []),
    # the hindsight pass on (cpu.yaml has it) and off; another device and ingest thread count
    "cpu.yaml, refine off, cuda:1, 3 workers": (
        REPO / "configs" / "cpu.yaml", ["refine.enabled=false", "device=cuda:1",
                                        "ingest.workers=3", "render.backend=torch"]),
}


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.parametrize("frames", [None, {"start": 3, "stop": 40, "stride": 2}])
def test_every_stage_keeps_the_config_hash_it_had(name, frames):
    path, overrides = CONFIGS[name]
    config = load_config(path, overrides).model_dump(mode="json")
    old = _old_hashes(config, frames)
    assert set(old) == set(STAGE_CONFIG_SECTIONS)
    for stage, value in old.items():
        assert stage_config_hash(stage, config, frames) == value, stage


def test_the_refine_switch_and_the_backend_reach_only_the_hashes_that_read_them():
    a = load_config(REPO / "configs" / "cpu.yaml").model_dump(mode="json")
    b = load_config(REPO / "configs" / "cpu.yaml", ["render.backend=torch",
                                                    "device=cuda:1"]).model_dump(mode="json")
    changed = {s for s in STAGE_CONFIG_SECTIONS
               if stage_config_hash(s, a) != stage_config_hash(s, b)}
    # the device name is no stage's; the backend is the stages' but not the checkpoints'
    assert changed == {"slam", "refine", "export", "evaluate"}


def test_the_table_names_every_section_of_the_config():
    read = {k for sections in STAGE_CONFIG_SECTIONS.values() for k in sections}
    assert read | set(NO_STAGE_READS) == set(EndoMDConfig.model_fields)
    assert not read & set(NO_STAGE_READS)
