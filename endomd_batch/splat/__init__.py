"""Gaussian fields and the differentiable renderer (pure PyTorch reference, gsplat on CUDA).

The package exports what a caller composes with: the camera, the field, the render API and the
PLY format. The field operations (splat/field.py), densification and pruning (splat/densify.py)
and the static field's strategy (splat/strategy.py) are imported from their modules."""

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.field import GaussianField, Gaussians
from endomd_batch.splat.ply import read_ply, write_ply
from endomd_batch.splat.render import FieldRender, RenderResult, composite, render, render_field
from endomd_batch.splat.settings import (
    DensifySettings,
    FieldSettings,
    PruneSettings,
    RenderSettings,
)

__all__ = [
    "Camera",
    "DensifySettings",
    "FieldRender",
    "FieldSettings",
    "GaussianField",
    "Gaussians",
    "PruneSettings",
    "RenderResult",
    "RenderSettings",
    "composite",
    "read_ply",
    "render",
    "render_field",
    "write_ply",
]
