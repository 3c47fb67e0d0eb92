"""Typed, validated settings: pydantic models, YAML presets with `extends:`, `--set` overrides.

Every section is importable from here (and from config.models), whichever component's module
defines it."""

from endomd_batch.config.loader import (
    apply_overrides,
    config_to_yaml,
    load_config,
    parse_set_options,
    validate_config,
)
from endomd_batch.config.models import (
    CheckpointSettings,
    DecompositionSettings,
    DensifySettings,
    EndoMDConfig,
    EvaluationSettings,
    ExportSettings,
    FieldSettings,
    GateSettings,
    IngestSettings,
    LensEvidenceSettings,
    MappingSettings,
    MatchingSettings,
    MemorySettings,
    PruneSettings,
    RenderSettings,
    TrackingSettings,
)

__all__ = [
    "CheckpointSettings",
    "DecompositionSettings",
    "DensifySettings",
    "EndoMDConfig",
    "EvaluationSettings",
    "ExportSettings",
    "FieldSettings",
    "GateSettings",
    "IngestSettings",
    "LensEvidenceSettings",
    "MappingSettings",
    "MatchingSettings",
    "MemorySettings",
    "PruneSettings",
    "RenderSettings",
    "TrackingSettings",
    "apply_overrides",
    "config_to_yaml",
    "load_config",
    "parse_set_options",
    "validate_config",
]
