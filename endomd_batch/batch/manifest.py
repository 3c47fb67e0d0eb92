"""Cohort manifests: which sequences to process, where, and with which config.

Relative paths in a manifest are resolved against the manifest file's own folder, so a manifest
means the same thing whatever the working directory is.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from endomd_batch.config.loader import _format_validation_error, read_yaml_mapping
from endomd_batch.data.summary import find_summary_sheet, read_summary_sheet
from endomd_batch.errors import ConfigError, InputError

_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FramesSpec(_Model):
    start: int = Field(0, ge=0)
    stop: int | None = Field(None, ge=1)
    stride: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _order(self) -> FramesSpec:
        if self.stop is not None and self.stop <= self.start:
            raise ValueError("stop must be greater than start")
        return self


def check_sequence_id(seq_id: str) -> str:
    """An id names a folder under the output root: no separators, no '..', not absolute."""
    if not _SAFE_ID.match(seq_id) or ".." in seq_id:
        raise ValueError(
            f"sequence id {seq_id!r} must be a plain name (letters, digits, '.', '_', '-'); "
            "it may not contain '/', '..' or be an absolute path"
        )
    return seq_id


class SequenceEntry(_Model):
    id: str
    path: str | None = Field(
        None, description="Folder relative to dataset_root (default: the id)."
    )
    frames: FramesSpec | None = None
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="Config overrides for this sequence (dotted keys)."
    )

    @field_validator("id")
    @classmethod
    def _safe_id(cls, v: str) -> str:
        return check_sequence_id(v)

    @field_validator("path")
    @classmethod
    def _safe_path(cls, v: str | None) -> str | None:
        if v is None:
            return v
        p = Path(v)
        if p.is_absolute() or ".." in p.parts:
            raise ValueError(f"path {v!r} must be relative to dataset_root without '..'")
        return v


class TagSelection(_Model):
    """Select sequences from the dataset's summary sheet by tag (how the paper built its set)."""

    tags_any: list[str] = Field(default_factory=list, description="Keep if any of these tags.")
    tags_all: list[str] = Field(default_factory=list, description="Keep only if all these tags.")
    kind: Literal["registered", "deformation", "screening", "any"] = "registered"
    exclude: list[str] = Field(default_factory=list, description="Sequence names to drop.")
    frames: FramesSpec | None = None


class SynthEntry(_Model):
    """A synthetic sequence to generate when dataset_root lacks it (the demo cohort)."""

    id: str
    options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("id")
    @classmethod
    def _safe_id(cls, v: str) -> str:
        return check_sequence_id(v)


class Manifest(_Model):
    cohort: str
    dataset_root: Path
    output_root: Path
    config: Path | None = None
    overrides: dict[str, Any] = Field(default_factory=dict, description="Cohort-wide overrides.")
    sequences: list[SequenceEntry] = Field(default_factory=list)
    select: TagSelection | None = None
    synthesize: list[SynthEntry] = Field(
        default_factory=list,
        description="Synthetic sequences generated into dataset_root when missing.",
    )
    retries: int | None = Field(
        None, ge=0, le=20,
        description="Times a failed job is retried before it is marked failed (default 2; "
        "`process --retries` wins). Not a config setting: it must not change config hashes.",
    )
    source: Path | None = Field(None, exclude=True)

    @field_validator("cohort")
    @classmethod
    def _safe_cohort(cls, v: str) -> str:
        return check_sequence_id(v)


def load_manifest(path: str | Path) -> Manifest:
    path = Path(path)
    data = read_yaml_mapping(path, "manifest")
    try:
        m = Manifest.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc), path) from None
    base = path.resolve().parent
    m = m.model_copy(
        update={
            "dataset_root": (base / m.dataset_root).resolve(),
            "output_root": (base / m.output_root).resolve(),
            "config": None if m.config is None else (base / m.config).resolve(),
            "source": path.resolve(),
        }
    )
    ids = [s.id for s in m.sequences]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ConfigError(f"sequence id {dup[0]!r} is listed twice", path)
    if not m.sequences and m.select is None:
        raise ConfigError("manifest lists no sequences (give 'sequences:' or 'select:')", path)
    return m


def resolve_sequences(m: Manifest) -> list[SequenceEntry]:
    """The listed sequences plus those the tag selection picks from the summary sheet."""
    out = list(m.sequences)
    if m.select is not None:
        sheet = find_summary_sheet(m.dataset_root)
        if sheet is None:
            raise InputError(
                "manifest selects by tags but the dataset root has no summary sheet "
                "(C3VDv2_Data_Summary_Sheet_v1.xlsx or .csv)",
                m.dataset_root,
            )
        infos = read_summary_sheet(sheet)
        sel = m.select
        want_any = {t.strip().lower() for t in sel.tags_any}
        want_all = {t.strip().lower() for t in sel.tags_all}
        listed = {s.id for s in out}
        for name in sorted(infos):
            info = infos[name]
            if name in listed or name in sel.exclude:
                continue
            if sel.kind != "any" and info.kind != sel.kind:
                continue
            tags = set(info.tags)
            if want_any and not (tags & want_any):
                continue
            if want_all and not want_all <= tags:
                continue
            out.append(SequenceEntry(id=check_sequence_id(name), frames=sel.frames))
    return out


def sequence_dir(m: Manifest, entry: SequenceEntry) -> Path:
    return m.dataset_root / (entry.path or entry.id)


def output_dir(m: Manifest, entry: SequenceEntry) -> Path:
    out = (m.output_root / entry.id).resolve()
    if out.parent != m.output_root.resolve():
        raise ConfigError(f"sequence id {entry.id!r} would place outputs outside the output root", m.source)
    return out
