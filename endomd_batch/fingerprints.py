"""Content hashes that decide whether a job's inputs changed: pure functions on plain values,
a leaf (standard library only), so the ingest, the jobs and the checkpoints share them without
importing one another.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

CHUNK = 1 << 20

# Ingest settings that change how fast a store is written, not what it holds, with the value the
# hashes see for them: the default's, so stores written before they were left out (with the
# default) keep their fingerprint and store hash.
INGEST_CONTENT_NEUTRAL: dict[str, Any] = {"workers": 0}

# Config sections that do not change what the SLAM computes: the device name (cuda:0 vs cuda:1),
# the later stages' settings, and how often it checkpoints.
SLAM_NEUTRAL_SECTIONS = ("device", "export", "evaluation", "checkpoint", "coverage")


def hash_json(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def update_from_file(h, path: Path) -> None:
    """Feed a file's bytes to hash `h` in 1 MiB chunks (frame stores run to gigabytes)."""
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(CHUNK), b""):
            h.update(chunk)


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    update_from_file(h, path)
    return h.hexdigest()


def hash_files(paths: list[Path]) -> str:
    """Content hash of files (name + bytes), in the given order; a missing file hashes as such."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode() + b"\0")
        if not p.is_file():
            h.update(b"<missing>")
            continue
        update_from_file(h, p)
    return h.hexdigest()


def hash_tree_stat(root: Path | None) -> str:
    """Names, sizes and mtimes under a folder (ground truth: large, and rewritten only by synth)."""
    h = hashlib.sha256()
    if root is None or not root.is_dir():
        return h.hexdigest()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def ingest_content_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """The ingest settings (model_dump, json mode) with the content-neutral ones at the value
    the hashes see."""
    return {**settings, **{k: v for k, v in INGEST_CONTENT_NEUTRAL.items() if k in settings}}


def ingest_params_for_hash(params: dict[str, Any]) -> dict[str, Any]:
    """A store's recorded `ingest_params` as its fingerprint and store hash see them."""
    settings = params.get("settings")
    if not isinstance(settings, dict):
        return params
    return {**params, "settings": ingest_content_settings(settings)}


def store_hash(attrs) -> str:
    """What a frame store holds, from its attributes: its sources' content hash and the ingest
    parameters (not those that only change the speed). Ties the SLAM, its checkpoints and the
    matcher cache to one store."""
    params = attrs.get("ingest_params")
    if isinstance(params, dict):
        params = ingest_params_for_hash(params)
    blob = json.dumps({"content": attrs.get("input_content_hash"), "params": params},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def ingest_config_hash(ingest: dict[str, Any], frames: dict[str, Any] | None) -> str:
    """The ingest job's config hash (its section and frame range)."""
    return hash_json({"ingest": ingest_content_settings(ingest), "frames": frames})


def slam_config_hash(config: dict[str, Any]) -> str:
    """What the SLAM's result depends on (a resolved config, model_dump in json mode): the slam
    stage's skip test uses it. Of the hindsight pass only whether it runs (the SLAM's outputs
    then go to online/); with it off the hash is what it was before the pass existed."""
    kept = {k: v for k, v in config.items() if k not in SLAM_NEUTRAL_SECTIONS + ("refine",)}
    if config.get("refine", {}).get("enabled"):
        kept["refine"] = {"enabled": True}
    return hash_json(kept)


def refine_config_hash(config: dict[str, Any]) -> str:
    """What the hindsight pass's result depends on: everything the SLAM's does, and its own
    section whole."""
    return hash_json({k: v for k, v in config.items() if k not in SLAM_NEUTRAL_SECTIONS})


def checkpoint_config_hash(config: dict[str, Any]) -> str:
    """`slam_config_hash` less the requested rasterizer (`render.backend`): a checkpoint records
    the backend that ran, resolved for its device, and is compared on that instead, so `auto`
    and the backend it resolves to resume each other's checkpoints, and `auto` resolved to
    another backend on another worker does not."""
    render = {k: v for k, v in config.get("render", {}).items() if k != "backend"}
    return slam_config_hash({**config, "render": render})
