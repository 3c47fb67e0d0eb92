"""The reliability gate g_t = [ρ_t ≥ τ_ρ ∧ N_valid ≥ τ_n] (Eq. 3)."""

from __future__ import annotations

from endomd_batch.config.models import GateSettings


def gate(rho: float, n_valid: int, settings: GateSettings) -> bool:
    return rho >= settings.min_match_fraction and n_valid >= settings.min_valid_pairs
