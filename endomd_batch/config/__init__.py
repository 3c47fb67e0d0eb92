"""Typed, validated settings: pydantic models, YAML presets with `extends:`, `--set` overrides.

Every section is importable from here (and from config.models), whichever component's module
defines it: the list of names is config.models' `__all__`, kept once."""

from endomd_batch.config import models as _models
from endomd_batch.config.loader import (
    apply_overrides,
    config_to_yaml,
    load_config,
    parse_set_options,
    validate_config,
)
from endomd_batch.config.models import *  # noqa: F403 (the sections and EndoMDConfig, by __all__)

__all__ = [*_models.__all__, "apply_overrides", "config_to_yaml", "load_config",
           "parse_set_options", "validate_config"]
