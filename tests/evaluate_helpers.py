"""A tiny synthetic SLAM run to evaluate and report on (shared by the evaluation/report tests)."""

from pathlib import Path

from endomd_batch.config import IngestSettings, config_to_yaml, load_config
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.job.slam_stage import run_slam_stage

OVERRIDES = ["device=cpu", "mapping.iterations=2", "render.backend=torch",
             "ingest.width_px=84", "ingest.height_px=67"]


def make_run(root: Path, names=("s0",), frames: int = 16, extra=()) -> Path:
    """Synthesize, ingest and run the SLAM on each name; returns the output root."""
    data, out = root / "data", root / "out"
    for k, name in enumerate(names):
        generate_sequence(data, SynthSpec(name=name, frames=frames, width=200, height=160,
                                          seed=5 + k, flush_count=1, flush_frames=3,
                                          drop_count=2, debris_count=1))
        cfg = load_config(None, OVERRIDES + list(extra))
        d = out / name
        ingest_sequence(data / name, d / "frames.h5", IngestSettings(width_px=84, height_px=67),
                        sequence_id=name)
        run_slam_stage(d / "frames.h5", d, cfg)
        assert config_to_yaml(cfg) == (d / "config.yaml").read_text()
    return out
