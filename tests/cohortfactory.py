"""A tiny cohort for the orchestration tests: a few 80×64 synthetic sequences, a fast config."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import h5py
import numpy as np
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
    # checkpoints every 3 frames, so killed SLAM jobs resume from one (10-frame sequences)
    "checkpoint": {"every_frames": 3},
}
REPO = Path(__file__).resolve().parents[1]
TIMING_COLUMNS = {"track_ms", "map_ms"}
NOT_COMPARED = ("ledger.sqlite",)  # plus the matcher caches: same content, write-order layout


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
    path = tmp / f"manifest_{out.replace('/', '_')}.yaml"
    path.write_text(yaml.safe_dump(manifest))
    return path


def _frames_csv_without_timings(path: Path) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _h5_content(path: Path) -> dict:
    import hdf5plugin  # noqa: F401

    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
        out["attrs"] = {k: str(v) for k, v in f.attrs.items()}
    return out


def compared_files(root: Path) -> list[str]:
    """The files of a sequence folder `assert_same_outputs` compares (relative paths)."""
    # checkpoints hold the per-frame log with its timings: compared through the outputs
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if p.is_file() and p.name not in NOT_COMPARED and ".matches." not in p.name
                  and "checkpoints" not in p.relative_to(root).parts)


def assert_same_outputs(ref: Path, other: Path) -> int:
    """Byte-identical files, except: frames.csv, metrics.json and slam_run.json without their
    timings (and resume point), HDF5 by content (layout may depend on write order), and the SLAM
    checkpoints (their per-frame log has timings; what they restore is in the outputs).
    Returns how many files were compared."""
    files = compared_files(ref)
    others = compared_files(other)
    assert files == others, (sorted(set(files) - set(others)), sorted(set(others) - set(files)))
    for rel in files:
        a, b = ref / rel, other / rel
        if a.name == "frames.csv":
            assert _frames_csv_without_timings(a) == _frames_csv_without_timings(b), rel
        elif a.name == "slam_run.json":
            # run telemetry: seconds, peak memory and the resume point differ by nature
            ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
            assert {k: ja.get(k) for k in ("device", "frames")} == \
                {k: jb.get(k) for k in ("device", "frames")}, rel
        elif a.name == "refine_run.json":
            # the hindsight pass's telemetry: its seconds and resume point differ by nature
            ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
            keep = ("status", "frames", "n_static", "n_static_online", "stats", "switches")
            assert {k: ja.get(k) for k in keep} == {k: jb.get(k) for k in keep}, rel
        elif a.name == "metrics.json":
            ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
            ja.pop("runtime", None), jb.pop("runtime", None)
            assert ja == jb, rel
        elif a.suffix == ".h5":
            ca, cb = _h5_content(a), _h5_content(b)
            assert ca.keys() == cb.keys(), rel
            for k in ca:
                if isinstance(ca[k], np.ndarray):
                    assert np.array_equal(ca[k], cb[k]), f"{rel}:{k}"
                elif k == "attrs":
                    assert ca[k] == cb[k], rel
        else:
            assert a.read_bytes() == b.read_bytes(), rel
    return len(files)
