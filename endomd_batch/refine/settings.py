"""Settings of the offline hindsight pass (endomd_batch/refine/), mounted at `refine:`."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from endomd_batch.settings_base import Section


class RefineSettings(Section):
    """The hindsight pass between slam and export (README "Hindsight pass"). It holds the whole
    recording, so the lens evidence of a frame compares against earlier *and* later frames, the
    static map is re-fitted with the final masks left out and the poses are refined against it.
    Every threshold is physical (frames, pixels, mm), not a fit to a data set."""

    enabled: bool = Field(
        True,
        description="Run the pass: the online SLAM's outputs go to <sequence>/online/ and the "
        "refined ones take the usual names. Off (paper.yaml): the online outputs are the "
        "sequence's outputs, bit for bit as without this section.",
    )
    masks: bool = Field(
        True,
        description="Decide the lens masks from the whole recording (both directions in time, "
        "within a flush interval). Off: the online masks (EXR channel Y) are the final ones.",
    )
    trajectory: bool = Field(
        False,
        description="Refine every reliable frame's pose against the map on the pixels the "
        "final masks leave (photometric + depth); a refined pose is kept only where it lowers "
        "the frame's own residual. Off by default: against a map built from the same online "
        "poses it removes a frame's inconsistency with the map, not the drift both share, and "
        "it raised the ATE on held-out sequences (README \"Hindsight pass\").",
    )
    fit_exclusion: Literal["agreed", "final"] = Field(
        "agreed",
        description="Which pixels the re-fit leaves out: `agreed`, where the final mask and the "
        "online pass's mask (its transient/lens EXR) both call an artefact; `final`, wherever "
        "the final mask does. Leaving a pixel out costs an observation of the tissue behind it, "
        "which through a thin or transparent artefact is nearly right (README \"Hindsight "
        "pass\": figures for both).",
    )
    map: bool = Field(
        True,
        description="Re-fit the static map over all reliable frames with the final masks left "
        "out: prune Gaussians that only masked pixels support or that unmasked frames see "
        "through, densify where a surface is seen unobstructed, fit.",
    )
    gaps_frames: list[int] = Field(
        [2, 4, 8, 16], min_length=1,
        description="Gaps k to the frames t−k and t+k each frame is compared with (the online "
        "evidence's gaps, now in both directions).",
    )
    persistence_frames: float = Field(
        50.0, gt=1.0,
        description="Expected time an artefact stays on (or away from) a pixel, in frames: the "
        "two-state smoother's switching probability is its inverse. Drops and debris sit on the "
        "lens for tens to hundreds of frames, until a flush; 50 frames ≈ 1.7 s at 30 fps.",
    )
    flat_texture_ratio: float = Field(
        4.0, gt=1.0,
        description="A flat patch over texture votes lens: where the prediction (the other "
        "frame warped by the rigid flow) has texture but the frame is flat — below the online "
        "min_texture_std — and the other frame is flat at the same pixel too, and the "
        "prediction's patch variance is at least this multiple of the frame's. A film or a "
        "blurred drop low-passes the tissue behind it and stays put.",
    )
    depth_disagree_rel: float = Field(
        0.2, gt=0.0,
        description="Where the frame's depth is missing, or nearer than the online map's "
        "rendered depth by more than this fraction, the scene hypothesis takes the map's depth "
        "(a drop or debris reads spurious near-lens depth or none; the map holds the wall).",
    )
    mask_dilate_px: int = Field(
        2, ge=0, le=15,
        description="The final masks, dilated by this (px), are left out of the re-fit and the "
        "pose residual: an artefact's soft rim smears a pixel or two beyond the called mask.",
    )
    support_rel_tol: float = Field(
        0.05, gt=0.0,
        description="A Gaussian is supported by an unmasked pixel whose depth is within this "
        "fraction of the Gaussian's depth there; a frame measured free space through it when "
        "its depth is farther by more than this (plus the Gaussian's 2σ).",
    )
    map_iterations: int = Field(
        2, ge=0,
        description="Adam steps of the static field per drawn frame in the re-fit.",
    )
    map_epochs: int = Field(
        1, ge=1, le=10,
        description="The re-fit draws this many × the reliable frames, each uniformly from the "
        "whole recording (a global fit: fitting the frames in order would let the last ones "
        "overwrite what the first ones saw).",
    )
    map_lr_scale: float = Field(
        0.3, gt=0.0, le=1.0,
        description="The re-fit's learning rates as a share of the SLAM's: it starts from a "
        "converged map with fresh Adam moments, whose first steps move every parameter by its "
        "full learning rate whatever its gradient — a fine-tune takes smaller ones.",
    )
    pose_iterations: int = Field(
        4, ge=0, description="Adam steps of a frame's pose correction against the map."
    )
    pose_downsample: int = Field(
        1, ge=1, le=8,
        description="The pose correction renders at 1/this resolution (a render costs ~this² "
        "less); its sub-pixel corrections need the full-resolution texture (README).",
    )
    pose_lr_rad: float = Field(
        2e-4, gt=0.0,
        description="Adam step of the pose correction's rotation (rad): 2e-4 rad moves a pixel "
        "at 168 px focal length by ~0.03 px, fine against the ~0.3 px per frame motion.",
    )
    pose_lr_mm: float = Field(
        0.01, gt=0.0,
        description="Adam step of the pose correction's translation (mm); the online ATE is "
        "~0.2–0.3 mm, so a few steps can move a pose by its error.",
    )
    checkpoint_every_frames: int = Field(
        50, ge=0,
        description="Write the re-fit's state every this many frames (0: never); a killed "
        "refine resumes from it to the same result.",
    )
