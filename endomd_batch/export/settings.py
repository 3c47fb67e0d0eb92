"""Settings of the exports that are computed from a finished run (the TSDF mesh)."""

from __future__ import annotations

from pydantic import Field, model_validator

from endomd_batch.settings_base import Section


class ExportSettings(Section):
    """TSDF fusion of the rendered static RGB-D at the reliable keyframes (design §4 mesh.ply)."""

    mesh: bool = Field(True, description="Write mesh.ply (TSDF fusion of the static field).")
    voxel_mm: float = Field(
        0.5, gt=0.0, le=50.0, description="TSDF voxel edge length in mm."
    )
    trunc_mm: float = Field(
        2.0, gt=0.0, le=200.0,
        description="TSDF truncation distance in mm (a few voxels: thinner loses surface, "
        "thicker merges the opposite colon wall into folds).",
    )
    depth_max_mm: float = Field(
        80.0, gt=0.0, description="Rendered depth beyond this is not fused (the far lumen)."
    )
    min_alpha: float = Field(
        0.5, gt=0.0, le=1.0,
        description="Fuse a rendered pixel only where the static silhouette reaches this: "
        "thin coverage gives unreliable expected depth.",
    )
    max_views: int = Field(
        200, ge=1, description="At most this many keyframes are fused (evenly spaced)."
    )
    min_fragment_fraction: float = Field(
        0.05, ge=0.0, le=1.0,
        description="Connected pieces with fewer triangles than this fraction of the largest "
        "piece are removed (floaters from stray Gaussians).",
    )
    min_fragment_triangles: int = Field(
        20, ge=0, description="Pieces with fewer triangles than this are removed as well."
    )

    @model_validator(mode="after")
    def _trunc_covers_a_voxel(self) -> ExportSettings:
        if self.trunc_mm < self.voxel_mm:
            raise ValueError("trunc_mm must be at least voxel_mm")
        return self
