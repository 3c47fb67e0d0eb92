"""A tiny cohort for the orchestration tests: a few 80×64 synthetic sequences, a fast config."""

from __future__ import annotations

from pathlib import Path

import yaml

from endomd_batch.data.synth import SynthSpec, generate_sequence

# the smallest run that still exercises every stage: 80×64, 2 mapping steps, few transients
TINY_CONFIG = {
    "extends": None,  # replaced by the path of configs/cpu.yaml
    "device": "cpu",
    "ingest": {"width_px": 80, "height_px": 64, "workers": 1},
    "mapping": {"iterations": 2},
    "decomposition": {"transient_per_frame": 50},
    "render": {"backend": "torch"},
    "export": {"voxel_mm": 1.0, "trunc_mm": 4.0},
}
REPO = Path(__file__).resolve().parents[1]


def make_dataset(root: Path, n: int = 3, frames: int = 10) -> list[str]:
    ids = []
    for i in range(n):
        name = f"tiny_{i:03d}"
        generate_sequence(root, SynthSpec(name=name, frames=frames, width=80, height=64, seed=i,
                                          flush_count=0, drop_count=1, debris_count=0),
                          workers=1)
        ids.append(name)
    return ids


def write_cohort(tmp: Path, dataset: Path, ids: list[str], out: str = "out",
                 extra: dict | None = None) -> Path:
    cfg = dict(TINY_CONFIG, extends=str(REPO / "configs" / "cpu.yaml"))
    (tmp / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    manifest = {"cohort": "tiny", "dataset_root": str(dataset), "output_root": str(tmp / out),
                "config": str(tmp / "tiny.yaml"), "sequences": [{"id": i} for i in ids]}
    manifest.update(extra or {})
    path = tmp / f"manifest_{out}.yaml"
    path.write_text(yaml.safe_dump(manifest))
    return path
