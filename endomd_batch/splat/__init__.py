"""Gaussian fields and the differentiable renderer (pure PyTorch reference, gsplat on CUDA)."""

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.densify import densify_from_frame, densify_mask, prune, prune_mask
from endomd_batch.splat.field import (
    GaussianField,
    Gaussians,
    add_gaussians,
    duplicate_gaussians,
    keep_gaussians,
    remove_gaussians,
    reset_gaussians,
    reset_opacities,
)
from endomd_batch.splat.ply import read_ply, write_ply
from endomd_batch.splat.render import FieldRender, RenderResult, render, render_field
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
    "add_gaussians",
    "densify_from_frame",
    "densify_mask",
    "duplicate_gaussians",
    "keep_gaussians",
    "prune",
    "prune_mask",
    "read_ply",
    "remove_gaussians",
    "render",
    "render_field",
    "reset_gaussians",
    "reset_opacities",
    "write_ply",
]
