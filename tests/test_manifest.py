import csv
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from seqfactory import write_plane_sequence

from endomd_batch.batch.cohort import run_cohort, sequence_config
from endomd_batch.batch.manifest import load_manifest, resolve_sequences
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.summary import normalise_tags
from endomd_batch.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SHEET_COLS = ["Colon", "Segment", "Phantom Number", "Video Number ", "Video Name", "Camera Speed",
              "Edge Enhancement", "Brightness", "Debris", "Deformation", "Open End Visible", "Tags",
              "Comments", "Qualitative Score", "Quantitative Score", "Youtube Preview URL ID",
              "Total Frames"]


def _write_sheet(root: Path, rows: list[tuple[str, str]]) -> None:
    with open(root / "C3VDv2_Data_Summary_Sheet_v1.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, SHEET_COLS)
        w.writeheader()
        for name, tags in rows:
            w.writerow({"Video Name": name, "Tags": tags, "Total Frames": 4})


def _manifest(tmp_path: Path, body: dict) -> Path:
    p = tmp_path / "m.yaml"
    base = {"cohort": "t", "dataset_root": "root", "output_root": "out",
            "config": str(REPO / "configs" / "cpu.yaml"),
            "overrides": {"ingest.width_px": 40, "ingest.height_px": 32}}
    p.write_text(yaml.safe_dump({**base, **body}))
    return p


def test_tags_are_normalised():
    assert normalise_tags("Zizag;  water on lens , Fast;") == ("zigzag", "water on lens", "fast")


def test_selection_by_tags_from_the_summary_sheet(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    _write_sheet(root, [("c1_a_t1_v1", "zigzag; Water on lens"), ("c1_b_t1_v2", "debris on lens"),
                        ("c1_c_t1_v1", "loop"), ("c1_full_t1_v1", "water on lens")])
    m = load_manifest(_manifest(tmp_path, {"select": {"tags_any": ["water on lens", "debris on lens"]}}))
    assert [e.id for e in resolve_sequences(m)] == ["c1_a_t1_v1", "c1_b_t1_v2"]


def test_per_sequence_overrides_layer_over_the_cohort(tmp_path):
    p = _manifest(tmp_path, {"sequences": [{"id": "a", "overrides": {"mapping.iterations": 2}},
                                           {"id": "b"}]})
    m = load_manifest(p)
    a, b = m.sequences
    assert sequence_config(m, a).mapping.iterations == 2
    assert sequence_config(m, b).mapping.iterations == 8  # cpu.yaml
    assert sequence_config(m, a, ["mapping.iterations=5"]).mapping.iterations == 5
    assert sequence_config(m, b).ingest.width_px == 40


@pytest.mark.parametrize("seq_id", ["../escape", "/abs", "a/b", ".."])
def test_ids_that_escape_the_output_root_are_rejected(tmp_path, seq_id):
    with pytest.raises(ConfigError, match="plain name"):
        load_manifest(_manifest(tmp_path, {"sequences": [{"id": seq_id}]}))


def test_malformed_manifest_and_unknown_keys(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("cohort: x\nsequences: [\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_manifest(p)
    with pytest.raises(ConfigError, match="unknown key 'sequencez'"):
        load_manifest(_manifest(tmp_path, {"sequencez": []}))


def test_cohort_one_bad_sequence_fails_alone(tmp_path):
    root = tmp_path / "root"
    write_plane_sequence(root, "good", n=4)
    write_plane_sequence(root, "nodepth", n=4)
    for f in (root / "nodepth" / "depth").iterdir():
        f.unlink()
    m = load_manifest(_manifest(tmp_path, {"sequences": [{"id": "good"}, {"id": "missing"},
                                                         {"id": "nodepth"}]}))
    outcomes = {o.id: o for o in run_cohort(m, log=lambda s: None)}
    assert outcomes["good"].ok
    assert not outcomes["missing"].ok and "not found" in outcomes["missing"].message
    assert not outcomes["nodepth"].ok and "has no depth" in outcomes["nodepth"].message
    with FrameStore(tmp_path / "out" / "good" / "frames.h5") as s:
        assert len(s) == 4 and s.width == 40
    saved = yaml.safe_load((tmp_path / "out" / "good" / "config.yaml").read_text())
    assert saved["ingest"]["width_px"] == 40 and saved["mapping"]["iterations"] == 8
    assert not (tmp_path / "out" / "missing").exists()
    assert not (tmp_path / "out" / "nodepth" / "frames.h5").exists()


def test_cli_process_reports_failures_and_exits_2(tmp_path):
    root = tmp_path / "root"
    write_plane_sequence(root, "good", n=3)
    p = _manifest(tmp_path, {"sequences": [{"id": "good"}, {"id": "missing"}]})
    r = subprocess.run([sys.executable, "-m", "endomd_batch", "process", str(p)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "missing" in errors[0] and "not found" in errors[0]
    assert "Traceback" not in r.stderr
    assert (tmp_path / "out" / "good" / "frames.h5").is_file()


def test_sequence_paths_must_stay_in_the_dataset_root(tmp_path):
    with pytest.raises(ConfigError, match="without '..'"):
        load_manifest(_manifest(tmp_path, {"sequences": [{"id": "a", "path": "../other"}]}))
