"""The one base class of every settings section (`ingest:`, `tracking:`, `render:`, …).

A leaf module: each component's settings live beside the component (slam/settings.py,
splat/settings.py, …) on this base, and config/models.py composes them into `EndoMDConfig`.
Unknown keys are rejected (`extra="forbid"`) and assignments are validated, so a section never
holds a value its loader would have refused.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A settings section: unknown keys rejected, assignments validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)
