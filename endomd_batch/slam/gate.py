"""The reliability gate g_t = [ρ_t ≥ τ_ρ ∧ N_valid ≥ τ_n] (Eq. 3) and safe mapping (Eq. 5)."""

from __future__ import annotations

from endomd_batch.slam.settings import GateSettings


def gate(rho: float, n_valid: int, settings: GateSettings) -> bool:
    return rho >= settings.min_match_fraction and n_valid >= settings.min_valid_pairs


def maps_static(reliable: bool, memory_enabled: bool) -> bool:
    """Eq. 5, safe mapping: the static field learns from a frame only when its pose is reliable
    (the gate is open, or it was relocalized or re-anchored); without memory (the paper's
    baseline) every frame is mapped."""
    return reliable or not memory_enabled
