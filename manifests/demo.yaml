# The bundled demo cohort: three synthetic degraded colonoscopy sequences that `process`
# generates into dataset_root on first run (C3VDv2 layout, ground truth under groundtruth/).
# Relative paths are resolved against this file's folder.
cohort: demo
dataset_root: ../data/demo
output_root: ../outputs/demo
config: ../configs/cpu.yaml
synthesize:
  - id: synth_000
    options: {frames: 80, width: 337, height: 270, seed: 0, flush_count: 2, flush_frames: 8}
  - id: synth_001
    options: {frames: 80, width: 337, height: 270, seed: 1, flush_count: 1, flush_frames: 12,
              drop_count: 6, debris_count: 1}
  - id: synth_002
    options: {frames: 80, width: 337, height: 270, seed: 2, flush_count: 2, flush_frames: 6,
              drop_count: 2, debris_count: 3}
sequences:
  - id: synth_000
  - id: synth_001
  - id: synth_002
    frames: {start: 0, stop: 80, stride: 1}
