# The paper's settings (EndoMD-SLAM, section 4). Every value is stated explicitly even where it
# equals the built-in default, so that this file documents the paper and cannot drift from it.
seed: 0
device: auto
ingest:
  width_px: 675          # "all evaluations ... at a resolution of 675 × 540"
  height_px: 540
tracking:
  transient_gamma: 2.0   # γ (Eq. 1)
gate:
  min_match_fraction: 0.15   # τ_ρ (Eq. 3)
  min_valid_pairs: 500       # τ_n (Eq. 3)
memory:
  enabled: true
  candidates: 10             # |C_t| (Eq. 4)
mapping:
  iterations: 25             # mapping iterations per frame
  lambda_rgb: 1.0            # λ_rgb (Eq. 7)
  lambda_depth: 1.0          # λ_d (Eq. 7)
  sh_degree: 0               # no spherical harmonics
decomposition:
  enabled: true
  transient_per_frame: 1000  # N_t (Eq. 8)
  w_transient: 0.01          # w_tr (Eq. 7)
  w_background: 0.01         # w_bg (Eq. 7)
render:
  light_falloff_exponent: 0.0  # the paper renders stored colours (no model of the scope's light)
refine:
  enabled: false             # the paper's online outputs exactly (no offline hindsight pass)
