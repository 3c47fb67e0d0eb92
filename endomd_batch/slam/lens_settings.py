"""Settings of the lens evidence (slam/lens.py), mounted at `decomposition.lens_evidence`."""

from __future__ import annotations

from pydantic import Field, model_validator

from endomd_batch.settings_base import Section


class LensEvidenceSettings(Section):
    """Lens evidence m_t (slam/lens.py): camera-attached artefacts stay at their pixels while the
    tissue moves with the rigid flow of the frame's depth and the tracked poses. Every threshold
    is a physical quantity (pixels of flow, NCC, frames), not a fit to a data set."""

    enabled: bool = Field(
        False,
        description="Compute the evidence and use it in Eq. 1 (tracking weight max(m, α^t)), "
        "Eq. 7–8 (static terms weighted by 1 − m, sparsity by 1 − m), Eq. 9 (transients seeded on "
        "m), safe mapping (no static densification where untrusted) and the retroactive "
        "clean-up. Off: the paper's Eq. 6–10 exactly.",
    )
    gaps_frames: list[int] = Field(
        [2, 4, 8, 16], min_length=1,
        description="Gaps k (processed frames) to the earlier reliable frames each frame is "
        "compared with: short gaps decide soon after an artefact appears, long ones give enough "
        "rigid flow where the camera moves slowly (≈ 0.2 mm/frame: < 1 px/frame near the view's "
        "centre).",
    )
    min_flow_px: float = Field(
        2.0, gt=0.0,
        description="Abstain below this rigid flow (px): the two hypotheses then predict patches "
        "that overlap by more than two thirds of a 7-px patch and cannot be told apart.",
    )
    patch_px: int = Field(
        7, ge=3, le=31,
        description="Side of the NCC patch (px, odd): large enough for a stable correlation, "
        "small against a drop's radius.",
    )
    highpass_sigma_px: float = Field(
        3.0, gt=0.0,
        description="σ of the Gaussian subtracted from the log image before the NCC (px): the "
        "scope's light shades the view smoothly and moves with it, so the high-pass keeps that "
        "image-fixed shading from looking camera-attached; texture finer than σ stays.",
    )
    noise_std: float = Field(
        0.02, gt=0.0,
        description="Noise of the high-passed log image (log units ≈ relative intensity): 8-bit "
        "quantisation and sensor noise are 1–2 grey levels on a mid-grey of ≈ 100; regularises "
        "the NCC so a flat patch correlates with nothing.",
    )
    min_texture_std: float = Field(
        0.03, ge=0.0,
        description="Abstain where the current patch's contrast (std of the high-passed log "
        "image) is below this: under ≈ 1.5 × the noise the NCC is dominated by noise.",
    )
    match_ncc: float = Field(
        0.6, gt=-1.0, le=1.0,
        description="A hypothesis explains a patch when its NCC reaches this (the same surface "
        "seen twice, resampled and noisy, correlates at 0.7–0.95).",
    )
    fail_ncc: float = Field(
        0.3, gt=-1.0, le=1.0,
        description="Both hypotheses fail when both NCCs stay below this (unrelated textures "
        "correlate at |NCC| ≲ 0.3 over a 7×7 patch).",
    )
    ncc_difference_scale: float = Field(
        0.5, gt=0.0,
        description="NCC(lens) − NCC(scene) that counts as one full unit of evidence per frame.",
    )
    evidence_per_frame: float = Field(
        1.0, gt=0.0,
        description="Log-odds added by one frame's decisive evidence (a likelihood ratio of "
        "e ≈ 2.7): a few agreeing frames decide, one frame never does from the prior.",
    )
    prior: float = Field(
        0.05, gt=0.0, lt=0.5,
        description="Prior probability that a pixel is covered by a lens artefact (drops and "
        "debris cover a few per cent of a degraded view); the log-odds decay toward it.",
    )
    half_life_frames: float = Field(
        8.0, gt=0.0,
        description="Evidence half-life (frames): an artefact that leaves (washed by a flush) "
        "fades in about the time evidence takes to build.",
    )
    max_log_odds: float = Field(
        6.0, gt=0.0, description="Clip of the log-odds, so old evidence can still fade."
    )
    threshold: float = Field(
        0.5, gt=0.0, lt=1.0, description="Call a pixel lens artefact where m_t reaches this."
    )
    fill_max_area_fraction: float = Field(
        0.05, ge=0.0, le=1.0,
        description="Fill enclosed holes of the lens mask up to this share of the image (a "
        "drop's inside refracts the moving scene, its rim stays); a larger enclosed region is "
        "more likely tissue seen between artefacts.",
    )
    free_space: bool = Field(
        True,
        description="A pixel whose 3D point (its depth) an earlier reliable frame saw through — "
        "that frame measured a surface behind it, farther by more than occlusion_rel_tol — is "
        "not static scene: it counts as 'both fail' (not trusted by the static map). This "
        "catches depth readings of the artefact itself or of the scene refracted by a drop; "
        "clean depth only violates it at depth edges, which are excluded.",
    )
    rim_close_px: int = Field(
        7, ge=0, le=31,
        description="Close gaps of the lens mask up to this width (px) before filling rims: the "
        "NCC decides per patch, so a gap narrower than a patch is below its resolution (0: off).",
    )
    occlusion_rel_tol: float = Field(
        0.1, gt=0.0,
        description="The earlier frame saw the point when its depth at the landing pixel is "
        "within this fraction of the point's depth (else: occluded, abstain).",
    )
    provisional_window_frames: int = Field(
        32, ge=0,
        description="Retroactive clean-up: static Gaussians densified within this many frames "
        "from pixels later called lens (and not confirmed as tissue since) are removed.",
    )
    transient_seed_share: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Eq. 9 with evidence: at most this share of N_t is drawn on pixels called "
        "lens (opacity from m_t); the rest as the paper samples.",
    )

    @model_validator(mode="after")
    def _check(self) -> LensEvidenceSettings:
        if self.patch_px % 2 == 0:
            raise ValueError("patch_px must be odd")
        if any(k < 1 for k in self.gaps_frames):
            raise ValueError("gaps_frames must be positive")
        if self.fail_ncc >= self.match_ncc:
            raise ValueError("fail_ncc must be below match_ncc")
        return self
