"""Content hashes that decide whether a job's inputs changed: pure functions on plain values,
a leaf (standard library only), so the ingest, the jobs and the checkpoints share them without
importing one another. Which config sections each stage's hash reads is `stage_config`.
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
