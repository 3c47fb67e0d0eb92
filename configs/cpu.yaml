# A preset that runs well on a 2-core CPU: quarter resolution and fewer mapping iterations.
# Used by the demo cohort. Everything not listed is the paper's setting.
extends: paper.yaml
device: cpu
ingest:
  width_px: 168
  height_px: 135
mapping:
  iterations: 8
decomposition:
  transient_per_frame: 250
  lens_evidence:
    enabled: true   # not in the paper: artefacts fixed to the lens told from tissue by their motion (README "Lens evidence")
densify:
  pixel_stride_px: 2     # one new Gaussian per 2×2 pixels: ~4× fewer Gaussians to render
render:
  light_falloff_exponent: 0.9   # the scope's light is at the camera (not in the paper; +5 dB static-vs-clean PSNR on the ablation sequences)
  light_cosine_exponent: 0.45   # ... and lights the wall by Lambert's cos θ (irradiance cos θ / d²: half the falloff's exponent)
refine:
  enabled: true   # not in the paper: the offline hindsight pass (README "Hindsight pass"); online outputs in online/
