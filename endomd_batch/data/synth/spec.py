"""`SynthSpec`: every setting of one synthetic degraded colonoscopy sequence, validated.

Lengths are in mm, speeds in mm per frame, image-space sizes are fractions of the image height
(so one spec gives the same scene at any resolution), angles in degrees.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from endomd_batch.errors import ConfigError

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_RESERVED_NAMES = {"groundtruth"}

# Frames a flush schedule keeps clean: before the first flush (tracking must start), between two
# flushes and after the last one (recovery must be measurable).
FLUSH_LEAD_MIN = 5
FLUSH_GAP_MIN = 3
FLUSH_TAIL_MIN = 3


class SynthSpec(BaseModel):
    """One synthetic sequence. Defaults give a fair C3VD-like stand-in with every degradation on."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field("synth_000", description="sequence folder name (the summary sheet's Video Name)")
    frames: int = Field(150, ge=2, le=100_000)
    width: int = Field(337, ge=16, le=4096, description="must keep the 1350:1080 aspect")
    height: int = Field(270, ge=13, le=4096)
    seed: int = Field(0, ge=0, le=2**63 - 1)

    # colon geometry
    colon_radius_mm: float = Field(14.0, ge=6.0, le=35.0, description="mean lumen radius")
    radius_variation: float = Field(
        0.2, ge=0.0, le=0.4, description="relative slow change of the radius along the colon"
    )
    fold_spacing_mm: float = Field(20.0, ge=6.0, le=200.0, description="mean haustral fold spacing")
    fold_depth_mm: float = Field(4.0, ge=0.0, le=10.0, description="mean haustral fold height")
    bend_radius_mm: float = Field(
        70.0, ge=40.0, le=10_000.0, description="smallest radius of curvature of the centreline"
    )

    # camera motion
    speed_median_mm: float = Field(0.2, gt=0.0, le=5.0, description="median camera speed, mm/frame")
    speed_max_mm: float = Field(0.7, gt=0.0, le=10.0, description="largest camera speed, mm/frame")
    wobble_mm: float = Field(2.0, ge=0.0, le=6.0, description="lateral offset from the centreline")
    wobble_deg: float = Field(10.0, ge=0.0, le=30.0, description="view direction wobble")
    roll_deg: float = Field(20.0, ge=0.0, le=180.0, description="roll about the viewing axis")

    # imaging
    specular: float = Field(0.15, ge=0.0, le=2.0, description="wet-mucosa highlight strength")
    noise_sigma: float = Field(1.0, ge=0.0, le=20.0, description="sensor noise, 8-bit levels")

    # lens degradations (camera-attached)
    drops: bool = Field(True, description="refracting water drops on the lens")
    drop_count: int = Field(4, ge=0, le=50)
    drop_radius: float = Field(0.07, gt=0.0, le=0.4, description="mean drop radius / height")
    debris: bool = Field(True, description="opaque debris blobs on the lens")
    debris_count: int = Field(2, ge=0, le=50)
    debris_radius: float = Field(0.06, gt=0.0, le=0.4, description="mean debris radius / height")
    drift: float = Field(
        0.0015, ge=0.0, le=0.05, description="lens contamination drift, image heights per frame"
    )
    lifetime_frames: float = Field(
        200.0, ge=5.0, description="mean frames a drop or debris blob stays before it vanishes"
    )
    flush_count: int = Field(2, ge=0, le=100, description="water-flush intervals")
    flush_frames: int = Field(15, ge=1, le=1000, description="length of each flush interval")
    flush_travel_mm: float | None = Field(
        None,
        gt=0.0,
        description="camera path length across each flush (last clean frame before to first "
        "clean frame after); None: the ordinary speed profile",
    )
    retreat_mm: float = Field(
        0.0, ge=0.0, le=500.0, description="the camera backs up this far (path length) once, "
        "still looking ahead, then advances again over the same wall; 0: it only advances"
    )
    retreat_at: float = Field(
        0.6, ge=0.05, le=0.95, description="where the retreat starts, as a share of the frames"
    )
    depth_corruption: bool = Field(
        False,
        description="corrupt depth where the lens is covered (seen through drops, debris at "
        "lens distance); off: depth is the model's, as in C3VDv2",
    )

    # harder lens artefacts (issue: the drops/debris above are easier than real ones). All off by
    # default, and each draws from its own random stream, so switching one off leaves the scene,
    # the path, the flushes and every other artefact unchanged. See `lens_artefacts.py`.
    film_count: int = Field(
        0, ge=0, le=5, description="thin water films: large soft regions, blurred, contrast reduced"
    )
    film_radius: float = Field(0.35, gt=0.0, le=1.0, description="mean film radius / height")
    film_haze: float = Field(
        0.08, ge=0.0, le=0.3, description="strongest contrast loss of a film (0.08: 8 % haze)"
    )
    film_blur: float = Field(
        0.008, ge=0.0, le=0.05, description="film blur, Gaussian σ in image heights"
    )
    refracting_drop_count: int = Field(
        0, ge=0, le=20, description="ball-lens drops: a magnified view inside, a bright meniscus"
    )
    sliding_drop_count: int = Field(
        0, ge=0, le=20, description="ball-lens drops sliding across the lens at `slide_speed`"
    )
    slide_speed: float = Field(
        0.01, gt=0.0, le=0.1, description="sliding-drop speed, image heights per frame"
    )
    slide_direction_deg: float = Field(
        90.0, ge=-360.0, le=360.0, description="sliding direction in the image (0: +u, 90: +v, down)"
    )
    drop_magnification: float = Field(
        1.8, ge=1.0, le=6.0, description="magnification inside a ball-lens drop, about its centre"
    )
    drop_inverted: bool = Field(
        False, description="ball-lens drops show the scene inverted (a real image, as a ball lens)"
    )
    stuck_drop_count: int = Field(
        0, ge=0, le=20, description="ball-lens drops on the lens from frame 0 to the last, unmoved "
        "(a flush does not remove them)"
    )
    stuck_debris_count: int = Field(
        0, ge=0, le=20, description="debris blobs on the lens from frame 0 to the last, unmoved"
    )
    artefact_radius_range: tuple[float, float] | None = Field(
        None, description="[min, max] radius / height of every drop and debris blob (log-uniform; "
        "films excepted); None: each kind's mean radius ×0.6…1.5"
    )
    depth_corruption_mode: Literal["model", "holes", "near", "noise", "mixed"] = Field(
        "model", description="with depth_corruption: what the depth shows under an artefact "
        "(model: refracted / lens-distance depth; holes: 0; near: spurious depth a few mm from the "
        "lens; noise: the model's depth with estimator noise; mixed: one of these per artefact)"
    )

    @field_validator("artefact_radius_range")
    @classmethod
    def _check_radius_range(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not 0.0 < v[0] <= v[1] <= 0.4:
            raise ValueError("artefact_radius_range must be [min, max] with 0 < min ≤ max ≤ 0.4")
        return v

    @field_validator("name")
    @classmethod
    def _check_name(cls, v: str) -> str:
        if not _NAME_RE.match(v) or ".." in v or v.lower() in _RESERVED_NAMES:
            raise ValueError(
                f"{v!r} is not a usable sequence name: letters, digits, '_', '-', '.', not "
                "starting with '.' or '-', and not 'groundtruth'"
            )
        return v

    @model_validator(mode="after")
    def _check_consistency(self) -> SynthSpec:
        if self.speed_max_mm < self.speed_median_mm:
            raise ValueError("speed_max_mm must be at least speed_median_mm")
        r_max = self.colon_radius_mm * (1.0 + self.radius_variation) * 1.1
        if self.bend_radius_mm < 1.6 * r_max:
            raise ValueError(
                f"bend_radius_mm={self.bend_radius_mm} is too tight for a lumen radius up to "
                f"{r_max:.1f} mm (the wall would fold over itself): use ≥ {1.6 * r_max:.0f}"
            )
        if self.wobble_mm > 0.35 * self.colon_radius_mm * (1.0 - self.radius_variation):
            raise ValueError("wobble_mm would take the camera too close to the wall")
        if self.flush_count:
            need = FLUSH_LEAD_MIN + self.flush_count * self.flush_frames
            need += (self.flush_count - 1) * FLUSH_GAP_MIN + FLUSH_TAIL_MIN
            if need > self.frames:
                raise ValueError(
                    f"{self.flush_count} flush interval(s) of {self.flush_frames} frames need at "
                    f"least {need} frames (clean lead-in {FLUSH_LEAD_MIN}, gaps {FLUSH_GAP_MIN}, "
                    f"tail {FLUSH_TAIL_MIN}); frames={self.frames}"
                )
            if self.flush_travel_mm is not None:
                per_frame = self.flush_travel_mm / (self.flush_frames + 1)
                if per_frame > self.speed_max_mm:
                    raise ValueError(
                        f"flush_travel_mm={self.flush_travel_mm} over {self.flush_frames + 1} "
                        f"steps needs {per_frame:.2f} mm/frame > speed_max_mm={self.speed_max_mm}"
                    )
        return self

    @property
    def tags(self) -> list[str]:
        """Summary-sheet tags (the real sheet's vocabulary) for the enabled degradations."""
        tags = []
        if (self.drops and self.drop_count) or self.film_count or self.refracting_drop_count \
                or self.sliding_drop_count or self.stuck_drop_count:
            tags.append("water on lens")
        if (self.debris and self.debris_count) or self.stuck_debris_count:
            tags.append("debris on lens")
        if self.flush_count:
            tags.append("water jet")
        return tags

    @property
    def has_lens_artefacts(self) -> bool:
        """Whether anything sits on the lens (flushes aside)."""
        tags = self.tags
        return "water on lens" in tags or "debris on lens" in tags

    def clean_lens(self, name: str | None = None) -> SynthSpec:
        """The clean-lens control: this spec with every lens artefact off (drops, debris, films,
        ball-lens, sliding and stuck drops, stuck debris) and everything else kept — flushes,
        colon, path, noise, depth corruption —, optionally under another `name`. Since every
        artefact has its own random stream, its clean frames, poses, depth (without artefacts)
        and flush schedule equal this spec's, byte for byte."""
        update = dict(LENS_ARTEFACTS_OFF)
        if name is not None:
            update["name"] = name
        return SynthSpec.model_validate({**self.model_dump(), **update})

    def to_yaml(self) -> str:
        """The spec as YAML. Fields added after the first release appear only when set, so the
        spec.yaml of a sequence that does not use them stays byte-identical to before."""
        data = self.model_dump(mode="json")
        for key in LATER_FIELDS:
            if getattr(self, key) == type(self).model_fields[key].default:
                del data[key]
        return yaml.safe_dump(data, sort_keys=False)

    @classmethod
    def from_yaml(cls, path: str | Path) -> SynthSpec:
        """Load a spec file; malformed YAML or invalid keys raise `ConfigError` naming the file."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read synth spec ({exc.strerror})", path) from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"malformed YAML ({exc})", path) from None
        if not isinstance(data, dict):
            raise ConfigError("a synth spec must be a mapping of settings", path)
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            key = ".".join(str(p) for p in first["loc"]) or "spec"
            raise ConfigError(f"{key}: {first['msg']}", path) from None


# What `SynthSpec.clean_lens` sets: every lens artefact off. A new artefact must be added here.
LENS_ARTEFACTS_OFF: dict[str, object] = {
    "drops": False, "debris": False, "film_count": 0, "refracting_drop_count": 0,
    "sliding_drop_count": 0, "stuck_drop_count": 0, "stuck_debris_count": 0,
}
# fields that `to_yaml` writes only when they differ from their default
LATER_FIELDS = (
    "film_count", "film_radius", "film_haze", "film_blur", "refracting_drop_count",
    "sliding_drop_count", "slide_speed", "slide_direction_deg", "drop_magnification",
    "drop_inverted", "stuck_drop_count", "stuck_debris_count", "artefact_radius_range",
    "depth_corruption_mode", "retreat_mm", "retreat_at",
)
