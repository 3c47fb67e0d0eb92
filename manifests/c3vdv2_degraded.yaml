# The paper's degradation benchmark on a real C3VDv2 download: every registered sequence whose
# summary-sheet tags include "water on lens" or "debris on lens" (22 sequences; doc §6). Point
# dataset_root at the folder holding camera_intrinsics.txt, the summary sheet and the unzipped
# sequences.
cohort: c3vdv2_degraded
dataset_root: /data/C3VDv2
output_root: ../outputs/c3vdv2_degraded
config: ../configs/paper.yaml
select:
  tags_any: ["water on lens", "debris on lens"]
  kind: registered
