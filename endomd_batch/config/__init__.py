"""Typed, validated settings: pydantic models, YAML presets with `extends:`, `--set` overrides."""

from endomd_batch.config.loader import (
    apply_overrides,
    config_to_yaml,
    load_config,
    parse_set_options,
    validate_config,
)
from endomd_batch.config.models import EndoMDConfig, IngestSettings

__all__ = [
    "EndoMDConfig",
    "IngestSettings",
    "apply_overrides",
    "config_to_yaml",
    "load_config",
    "parse_set_options",
    "validate_config",
]
