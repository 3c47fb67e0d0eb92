"""Settings of the ingest (`ingest:` in a config): C3VDv2 sequence → HDF5 frame store."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from endomd_batch.settings_base import Section


class IngestSettings(Section):
    """C3VDv2 → HDF5 frame store (omni → pinhole undistortion, depth decoding)."""

    width_px: int = Field(675, ge=16, le=4096, description="Processed image width (paper: 675).")
    height_px: int = Field(540, ge=16, le=4096, description="Processed image height (paper: 540).")
    fov_margin_px: float = Field(
        1.0,
        ge=0.0,
        le=64.0,
        description="Border of the source image (px) that the pinhole view keeps clear of when "
        "its focal length is chosen.",
    )
    fov_mask_threshold: int = Field(
        8,
        ge=0,
        le=255,
        description="Source pixels whose RGB stays at or below this value in every sampled frame "
        "form the scope's black corner mask; the pinhole view is kept inside the rest.",
    )
    fov_mask_frames: int = Field(
        8, ge=1, le=256, description="Frames sampled (evenly) to estimate the corner mask."
    )
    depth_edge_rel_tol: float = Field(
        0.02,
        ge=0.0,
        le=1.0,
        description="Depth is interpolated bilinearly only where the 4 source neighbours agree "
        "within this fraction of their minimum; elsewhere the nearest valid sample is taken, so "
        "depth never blends across an edge.",
    )
    depth_max_mm: float = Field(
        100.0, gt=0.0, description="C3VD depth encoding range: value/65535 · depth_max_mm."
    )
    compression: Literal["lz4", "gzip", "none"] = Field(
        "lz4",
        description="Chunk compression of the frame store: lz4 (fast; HDF5 filter 32004, readable "
        "with hdf5plugin; depth and validity compressed, RGB stored raw in the filter's layout, "
        "where LZ4 saves little), gzip (any HDF5 reader, ~20× slower to write) or none.",
    )
    compression_level: int = Field(1, ge=1, le=9, description="gzip level (compression: gzip).")
    workers: int = Field(
        0, ge=0, le=256, description="Decode threads (0 = one per CPU core)."
    )

    @model_validator(mode="after")
    def _even_aspect(self) -> IngestSettings:
        if self.width_px * 4 < self.height_px or self.height_px * 4 < self.width_px:
            raise ValueError("width_px/height_px aspect ratio must lie within 1:4 and 4:1")
        return self
