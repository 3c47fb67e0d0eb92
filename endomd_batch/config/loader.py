"""Load configs from YAML with `extends:` inheritance and dotted `key=value` overrides."""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.errors import ConfigError

_MAX_EXTENDS_DEPTH = 16


def read_yaml_mapping(path: Path, what: str = "config file") -> dict[str, Any]:
    """A YAML file holding a mapping (safe_load); every failure is a one-line ConfigError."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} not found", path) from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} ({exc.strerror})", path) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or "?"
        raise ConfigError(f"{where}malformed YAML ({problem})", path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"a {what} must hold a mapping", path)
    return data



def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: mappings merge key by key, everything else replaces."""
    out = copy.deepcopy(dict(base))
    for key, val in override.items():
        if isinstance(val, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], val)
        else:
            out[key] = copy.deepcopy(val)
    return out


def _resolve_file(path: Path, depth: int = 0, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in chain:
        raise ConfigError("circular 'extends:' chain", path)
    if depth > _MAX_EXTENDS_DEPTH:
        raise ConfigError("'extends:' chain too deep", path)
    data = read_yaml_mapping(path)
    parents = data.pop("extends", None)
    if parents is None:
        return data
    if isinstance(parents, str):
        parents = [parents]
    if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
        raise ConfigError("'extends:' must be a file name or a list of file names", path)
    merged: dict[str, Any] = {}
    for parent in parents:
        parent_path = (path.parent / parent) if not Path(parent).is_absolute() else Path(parent)
        merged = deep_merge(merged, _resolve_file(parent_path, depth + 1, chain + (path,)))
    return deep_merge(merged, data)


def parse_set_options(options: Iterable[str], source: str = "--set") -> dict[str, Any]:
    """`section.key=value` strings → nested dict (values parsed as YAML scalars)."""
    out: dict[str, Any] = {}
    for opt in options:
        if "=" not in opt:
            raise ConfigError(f"{source} {opt!r}: expected section.key=value")
        key, raw = opt.split("=", 1)
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise ConfigError(f"{source} {opt!r}: empty key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source} {opt!r}: {part} is set twice as value and section")
        node[parts[-1]] = value
    return out


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    return deep_merge(data, overrides)


def _format_validation_error(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        if err["type"] == "extra_forbidden":
            parts.append(f"unknown key '{loc}'")
        else:
            msg = err["msg"].removeprefix("Value error, ")
            parts.append(f"invalid value for '{loc}': {msg}")
    return "; ".join(parts)


def validate_config(data: Mapping[str, Any], source: str | Path | None = None) -> EndoMDConfig:
    try:
        return EndoMDConfig.model_validate(dict(data))
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc), source) from None


def load_config(
    path: str | Path | None = None,
    overrides: Iterable[str] | Mapping[str, Any] = (),
) -> EndoMDConfig:
    """Load a config file (or the built-in defaults for None) and apply overrides."""
    data: dict[str, Any] = {} if path is None else _resolve_file(Path(path))
    if isinstance(overrides, Mapping):
        extra = dict(overrides)
    else:
        extra = parse_set_options(overrides)
    data = apply_overrides(data, extra)
    return validate_config(data, path)


def config_to_yaml(cfg: EndoMDConfig) -> str:
    """The resolved config as YAML: every setting, explicit, loadable by load_config."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
