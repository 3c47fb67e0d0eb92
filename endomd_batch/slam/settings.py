"""Settings of the online SLAM: tracking (Eq. 1–2), the gate (Eq. 3), keyframe memory and
relocalization (Eq. 4), static mapping (Eq. 5, 7–8), the static–transient decomposition (Eq. 6–10)
and checkpoints. Mounted in the root config (config/models.py) at `tracking`, `gate`, `memory`,
`mapping`, `decomposition` and `checkpoint`; the paper's section-4 values are the defaults.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from endomd_batch.settings_base import Section
from endomd_batch.slam.lens_settings import LensEvidenceSettings
from endomd_batch.splat.settings import FieldSettings


class TrackingSettings(Section):
    """Transient-aware tracking (Eq. 1–2) and the keyframe policy."""

    transient_gamma: float = Field(
        2.0, ge=0.0, le=16.0, description="γ in m(u) = max(1 − α^t_{t−1}(u), 0)^γ (Eq. 1)."
    )
    huber_mm: float = Field(
        0.5, gt=0.0, description="Huber scale of the robust reweighting of 3-D residuals."
    )
    robust_iterations: int = Field(
        5, ge=0, le=100, description="Reweighting rounds of the Procrustes solve."
    )
    inlier_mm: float = Field(
        0.3, gt=0.0,
        description="A pair is consistent with the solved pose when its 3-D residual is below "
        "max(inlier_mm, inlier_depth_fraction · depth); ρ_t counts these.",
    )
    inlier_depth_fraction: float = Field(
        0.01, ge=0.0, le=1.0, description="Depth-relative part of the inlier threshold."
    )
    occlusion_rel_tol: float = Field(
        0.05, gt=0.0, le=1.0,
        description="ρ's overlap count: a current-frame point moved into the reference view counts "
        "as visible there when its depth agrees with the reference depth within this fraction.",
    )
    keyframe_min_rho: float = Field(
        0.5, ge=0.0, le=1.0,
        description="A tracked frame whose ρ against its keyframe falls below this becomes the "
        "next keyframe (overlap is running out).",
    )
    keyframe_max_translation_mm: float = Field(
        2.0, gt=0.0, description="…or once it is this far from its keyframe."
    )
    keyframe_max_rotation_deg: float = Field(
        10.0, gt=0.0, description="…or once it has turned this much from its keyframe."
    )


class GateSettings(Section):
    """Reliability gate g_t = [ρ_t ≥ τ_ρ ∧ N_valid ≥ τ_n] (Eq. 3)."""

    min_match_fraction: float = Field(
        0.15, ge=0.0, le=1.0, description="τ_ρ: minimum fraction of consistent correspondences."
    )
    min_valid_pairs: int = Field(
        500, ge=0, description="τ_n: minimum number of depth-valid correspondence pairs."
    )


class MemorySettings(Section):
    """Keyframe memory, relocalization (Eq. 4) and recovery after long blind intervals."""

    enabled: bool = Field(True, description="Off = the paper's baseline row (no gate, no reloc).")
    candidates: int = Field(
        10, ge=1, le=1000, description="|C_t|: keyframes retrieved per relocalization attempt."
    )
    bank_size: int = Field(
        256, ge=2, le=100_000,
        description="Most keyframes kept. When full, the keyframe most similar to another one "
        "(by global descriptor) is evicted, sparing the newest `protect_recent`.",
    )
    protect_recent: int = Field(
        8, ge=1, description="The newest keyframes are never evicted (tracking needs them)."
    )
    reanchor_frames: int = Field(
        3, ge=1, le=100,
        description="While lost, this many consecutive frames that track reliably against each "
        "other (but match no keyframe) re-anchor the map at the motion-prior pose.",
    )
    render_min_alpha: float = Field(
        0.8, gt=0.0, le=1.0,
        description="Relocalization against the map: rendered pixels with static alpha above "
        "this count as observed reference depth.",
    )
    motion_prior_frames: int = Field(
        5, ge=1, le=100,
        description="Constant-velocity motion prior while lost: the mean velocity of the last "
        "this many reliably tracked frames.",
    )
    motion_prior_max_frames: int = Field(
        200, ge=0,
        description="The motion prior is extrapolated at most this many frames, then held.",
    )
    motion_prior_decay: float = Field(
        0.95, ge=0.0, le=1.0,
        description="While lost, the prior's per-frame motion is multiplied by this each frame "
        "(1 = constant velocity): the longer the blind interval, the less the last velocity "
        "says about it.",
    )
    map_search_spacing_mm: float = Field(
        1.0, gt=0.0,
        description="Relocalization against the map renders hypotheses along the motion prior's "
        "path (from the last reliable pose to past the prior) this far apart.",
    )
    icp_iterations: int = Field(
        12, ge=1, le=200,
        description="Point-to-plane ICP steps aligning a frame's depth with a map render "
        "(geometry, not colour: the endoscope's light moves with it, so the map's colours seen "
        "from afar do not match a close-up).",
    )
    icp_max_distance_mm: float = Field(
        2.0, gt=0.0, description="ICP pairs farther apart than this (first step) are ignored."
    )
    map_search_max_hypotheses: int = Field(
        12, ge=1, le=200, description="At most this many map renders per relocalization."
    )
    map_search_overshoot: float = Field(
        1.5, ge=1.0, le=10.0,
        description="The hypotheses reach at least this multiple of the prior's travel (the "
        "prior is uncertain in distance far more than in direction).",
    )
    map_search_speed_mm: float = Field(
        0.5, ge=0.0,
        description="…and at least this speed (mm/frame) times the frames since the last "
        "reliable pose: endoscopes speed up and slow down while blind (C3VD: up to ≈0.7).",
    )


class MappingSettings(Section):
    """Static mapping (Eq. 5, 7–8)."""

    iterations: int = Field(25, ge=0, le=10000, description="Mapping iterations per frame.")
    lambda_rgb: float = Field(1.0, ge=0.0, description="λ_rgb: weight of the L1 colour loss.")
    lambda_depth: float = Field(1.0, ge=0.0, description="λ_d: weight of the L1 depth loss.")
    sh_degree: int = Field(
        0, ge=0, le=0, description="Spherical-harmonics degree (the paper disables SH: 0 only)."
    )
    window_keyframes: int = Field(
        8, ge=0, le=1000,
        description="Mapping iterations alternate between the current frame and a keyframe drawn "
        "(seeded) from the newest this many keyframes.",
    )
    current_frame_fraction: float = Field(
        0.5, ge=0.0, le=1.0, description="Share of the iterations spent on the current frame."
    )
    prune_every_frames: int = Field(
        1, ge=1, description="Prune low-opacity and oversized Gaussians every N mapped frames."
    )


class DecompositionSettings(Section):
    """Static–transient decomposition (Eq. 6–10)."""

    enabled: bool = Field(True, description="Off = single static field (ablation).")
    transient_per_frame: int = Field(
        1000, ge=1, le=1_000_000, description="N_t: transient Gaussians per frame (Eq. 9)."
    )
    w_transient: float = Field(0.01, ge=0.0, description="w_tr: weight of mean(α^t) (Eq. 7–8).")
    w_background: float = Field(0.01, ge=0.0, description="w_bg: weight of mean(1 − α^s) (Eq. 7–8).")
    initial_opacity: float = Field(
        0.05, gt=0.0, lt=1.0,
        description="Opacity of a new transient Gaussian ('a small initial opacity', Eq. 9): it "
        "starts nearly invisible and grows only where the static field fails.",
    )
    scale_factor: float = Field(
        0.5, gt=0.0,
        description="Initial transient scale (one sigma) as a fraction of the mean spacing of N_t "
        "samples over the frame, so that a frame's set can cover it whatever N_t and resolution.",
    )
    activity_min_px: float = Field(
        0.5, ge=0.0,
        description="τ_act (Eq. 10): a transient Gaussian whose total blending weight over its "
        "frame (in pixels) is below this is inactive and gets recycled.",
    )
    recycle_every_iterations: int = Field(
        5, ge=1, description="Recycle a frame's inactive transients every this many of its steps."
    )
    recycle_duplicate_fraction: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Share of recycled slots that duplicate the most active transients (split "
        "beside them); the rest are re-sampled at the pixels the composite explains worst.",
    )
    carry: bool = Field(
        True,
        description="Carry the previous frame's transient evidence into the new frame's set "
        "(lens artefacts move with the camera; how: carry_as); off: every set starts from Eq. 9 "
        "with the small initial opacity.",
    )
    carry_as: Literal["alpha", "gaussians"] = Field(
        "alpha",
        description="alpha: the new set is drawn afresh from the frame (Eq. 9: its depth, its "
        "colours), and each Gaussian's initial opacity is the previous frame's rendered α^t at "
        "its pixel, floored at initial_opacity: evidence carried in image space, as Eq. 1 "
        "carries it to the tracker. gaussians: the previous set itself moves with the camera "
        "(means, sizes, opacities, colours). Measured on the ablation sequences, 'gaussians' "
        "claims the same image regions frame after frame and leaves the newest part of the map "
        "under-fitted (README, 'Ablation').",
    )
    occlusion_aware_static: bool = Field(
        False,
        description="Read Eq. 6 as occlusion for the depth too: where the transient field covers "
        "a pixel, its observed depth is the artefact's, so the static depth term is weighted by "
        "(1 − α^t) (detached) and no static Gaussian is densified where the frame's carried α^t "
        "≥ 0.5. Off: Eq. 7–8 as written (the depth term at every valid pixel).",
    )
    transient_only_iterations: int | None = Field(
        None, ge=0,
        description="Transient-only fitting steps on a gate-closed frame (static frozen); "
        "None: mapping.iterations.",
    )
    lens_evidence: LensEvidenceSettings = Field(
        default_factory=LensEvidenceSettings,
        description="Camera-attached artefacts told from the tissue by their motion (not in the "
        "paper); works with the transient field off too (weights and densification only).",
    )

    field: FieldSettings = Field(
        default_factory=lambda: FieldSettings(
            lr_means_mm=0.02, lr_log_scales=0.01, lr_logit_opacities=0.5, lr_colors=0.02
        ),
        description="Parameterisation and learning rates of the transient Gaussians. A frame's set "
        "lives for that frame's few mapping steps, so its opacities and colours learn much faster "
        "than the static field's.",
    )

    @property
    def exports_masks(self) -> bool:
        """Whether a run writes transient masks (the field's α^t, the lens evidence, or both)."""
        return self.enabled or self.lens_evidence.enabled


class CheckpointSettings(Section):
    """Complete SLAM state written during a run, so an interrupted run resumes exactly."""

    every_frames: int = Field(
        25, ge=0, description="Write a checkpoint every this many processed frames (0: never)."
    )
    keep: int = Field(2, ge=1, le=100, description="Checkpoints kept (newest first).")
