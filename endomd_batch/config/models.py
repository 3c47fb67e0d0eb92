"""Every setting of endomd-batch, with units in the names and the paper's defaults.

Defaults equal the paper's section-4 values (configs/paper.yaml states them explicitly as well),
so a config file only lists what it changes. Unknown keys are rejected (`extra="forbid"`).

Each section lives beside its component on one base class (`settings_base.Section`): the SLAM's
in slam/settings.py and slam/lens_settings.py, ingest's in data/settings.py, the matchers' in
matching/settings.py, the splat layer's in splat/settings.py, the exports' and the evaluation's in
export/settings.py and evaluate/settings.py. This module composes them into `EndoMDConfig` and
re-exports every section, so `from endomd_batch.config.models import TrackingSettings` still works.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from endomd_batch.coverage.settings import CoverageSettings
from endomd_batch.data.settings import IngestSettings
from endomd_batch.evaluate.settings import EvaluationSettings
from endomd_batch.export.settings import ExportSettings
from endomd_batch.matching.settings import MatchingSettings
from endomd_batch.refine.settings import RefineSettings
from endomd_batch.settings_base import Section
from endomd_batch.slam.lens_settings import LensEvidenceSettings
from endomd_batch.slam.settings import (
    CheckpointSettings,
    DecompositionSettings,
    GateSettings,
    MappingSettings,
    MemorySettings,
    TrackingSettings,
)
from endomd_batch.splat.settings import (
    DensifySettings,
    FieldSettings,
    PruneSettings,
    RenderSettings,
)

__all__ = [
    "CheckpointSettings",
    "CoverageSettings",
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
    "RefineSettings",
    "RenderSettings",
    "Section",
    "TrackingSettings",
]


class EndoMDConfig(Section):
    """The resolved configuration of a run; saved beside every output as config.yaml."""

    seed: int = Field(0, ge=0, description="Seed of every random choice of a run.")
    device: Literal["auto", "cpu", "cuda"] | str = Field(
        "auto", description="Torch device: auto (cuda if available), cpu, cuda or cuda:N."
    )
    ingest: IngestSettings = Field(default_factory=IngestSettings)
    matching: MatchingSettings = Field(default_factory=MatchingSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)
    gate: GateSettings = Field(default_factory=GateSettings)
    memory: MemorySettings = Field(default_factory=MemorySettings)
    mapping: MappingSettings = Field(default_factory=MappingSettings)
    decomposition: DecompositionSettings = Field(default_factory=DecompositionSettings)
    checkpoint: CheckpointSettings = Field(default_factory=CheckpointSettings)
    refine: RefineSettings = Field(default_factory=RefineSettings)
    render: RenderSettings = Field(default_factory=RenderSettings)
    field: FieldSettings = Field(default_factory=FieldSettings)
    densify: DensifySettings = Field(default_factory=DensifySettings)
    prune: PruneSettings = Field(default_factory=PruneSettings)
    evaluation: EvaluationSettings = Field(default_factory=EvaluationSettings)
    export: ExportSettings = Field(default_factory=ExportSettings)
    coverage: CoverageSettings = Field(default_factory=CoverageSettings)

    @model_validator(mode="after")
    def _device_name(self) -> EndoMDConfig:
        d = self.device
        if d not in ("auto", "cpu", "cuda") and not (
            d.startswith("cuda:") and d[5:].isdigit()
        ):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {d!r}")
        return self
