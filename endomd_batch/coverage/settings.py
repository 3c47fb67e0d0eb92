"""Settings of the coverage stage (`coverage:`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from endomd_batch.settings_base import Section


class CoverageSettings(Section):
    """The tube model's grid and what counts as an observation (README "Coverage")."""

    enabled: bool = Field(True, description="Run the coverage stage (coverage.ply, "
                          "coverage_mesh.obj, coverage.json).")
    cell_mm: float = Field(1.0, gt=0.0, le=20.0, description="Cell length along the centreline.")
    cell_deg: float = Field(5.0, gt=0.0, le=45.0, description="Cell width in clock angle; "
                            "360 must be a multiple of it.")
    centreline_smoothing_mm: float = Field(
        6.0, gt=0.0, le=100.0,
        description="Gaussian σ (mm of arc length) smoothing the camera path into the "
        "centreline: longer than the scope's lateral wobble, shorter than a bend.")
    pixel_stride: int = Field(
        2, ge=1, le=16, description="Cast every n-th pixel's primary ray in each direction.")
    view: Literal["source", "store"] = Field(
        "source", description="source: the recorded frames' own view and depth (the omni image "
        "up to its black corners), when the source sequence is still where ingest read it; "
        "store: the frame store's pinhole view, which cuts the rim of the recorded image away.")
    use_depth: bool = Field(
        True, description="A pixel meets the wall at its recorded depth where it has one (else "
        "where its ray hits mesh.ply); false: always on the mesh.")
    lens_alpha: float = Field(
        0.5, gt=0.0, le=1.0,
        description="A pixel whose final transient mask reaches this observes nothing.")
    wall_band: float = Field(
        0.3, gt=0.0, le=1.0,
        description="A reconstructed triangle is wall of its cell when its distance from the "
        "centreline is within this fraction of the cell's wall radius (floaters and the far "
        "side of an overhang are not).")
    subcells: int = Field(
        3, ge=1, le=8, description="A cell is observed when rays met the wall in at least half "
        "of its subcells × subcells parts (as the ground truth asks half of a cell's area): one "
        "ray past a fold's crest does not make the cell behind it seen.")
    min_hole_mm2: float = Field(
        2.0, ge=0.0, description="Blind spots smaller than this are not listed as holes.")

    @field_validator("cell_deg")
    @classmethod
    def _divides_circle(cls, v: float) -> float:
        n = 360.0 / v
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"cell_deg={v} does not divide 360")
        return v

    @property
    def angle_cells(self) -> int:
        return int(round(360.0 / self.cell_deg))
