"""evaluate_sequence and the evaluate command on a real (tiny) synthetic SLAM run."""

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import OpenEXR
import pytest
from evaluate_helpers import make_run

from endomd_batch.data.framestore import FrameStore
from endomd_batch.evaluate.groundtruth import default_gt_dir, load_groundtruth
from endomd_batch.evaluate.image import psnr
from endomd_batch.evaluate.sequence import evaluate_sequence
from endomd_batch.evaluate.trajectory import associate, ate
from endomd_batch.export.tum import read_tum

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_root(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("evalseq"), names=("s0",))


def _copy_without_transient(run_root, tmp_path):
    """The run's outputs minus any transient field export (the SLAM may or may not write one)."""
    d = tmp_path / "s0"
    shutil.copytree(run_root / "s0", d)
    shutil.rmtree(d / "transient", ignore_errors=True)
    (d / "transient_renders.h5").unlink(missing_ok=True)
    return d


def test_metrics_json_of_a_run_without_transient_outputs(run_root, tmp_path):
    d = _copy_without_transient(run_root, tmp_path)
    m = evaluate_sequence(d)
    assert json.loads((d / "metrics.json").read_text()) == m
    ts_e, P = read_tum(d / "trajectory.txt")
    ts_g, Q = read_tum(d / "trajectory_gt.txt")
    i_e, i_g = associate(ts_e, ts_g)
    assert m["trajectory"]["ate_rmse_mm"] == pytest.approx(ate(P[i_e], Q[i_g]).rmse_mm, rel=1e-12)
    assert m["trajectory"]["ate_rmse_mm"] < 2.0
    assert len(m["trajectory"]["per_frame"]["ate_mm"]) == 16
    img = m["images"]
    assert img["available"] and img["n_frames"] == 16
    assert "no transient field" in img["composite_source"]
    assert 10 < img["composite_vs_observed"]["psnr_db"] < 60
    assert 0 < img["composite_vs_observed"]["ssim"] < 1
    assert img["composite_vs_observed"]["lpips"] is None and "unavailable" in img["lpips"]
    assert img["static_vs_clean"]["available"]
    assert 0 < img["depth_rmse_mm"] < 10
    assert not m["transient_masks"]["available"]
    assert m["gate"]["available"] and m["gate"]["n_flush"] == 3
    assert m["gate"]["recall"] == 1.0  # every flushed frame is gated out
    rt = m["runtime"]
    assert rt["fps"] == pytest.approx(1.0 / rt["total_s_per_frame"])


def test_ground_truth_is_brought_to_the_store_camera(run_root):
    """The remapped clean frame equals the observed frame away from lens artefacts."""
    with FrameStore(run_root / "s0" / "frames.h5") as s:
        gt = load_groundtruth(default_gt_dir(s.attrs, "s0"), s)
        f = s.frame(2)
        clean, mask = gt.clean(f.index), gt.transient(f.index)
    assert clean.shape == f.rgb.shape and mask.shape == f.valid.shape and 0 < mask.mean() < 0.5
    from scipy.ndimage import binary_dilation

    keep = ~binary_dilation(mask, iterations=2)
    assert psnr(clean[keep] / 255.0, f.rgb[keep] / 255.0) > 35
    shifted = np.roll(f.rgb, 1, axis=1)
    assert psnr(clean[keep] / 255.0, shifted[keep] / 255.0) < 33


def test_transient_outputs_drive_composite_and_mask_metrics(run_root, tmp_path):
    """Exported alpha = the true mask gives IoU 1; a transient render that is the observed frame
    (α = 1) makes the composite the observation exactly."""
    d = _copy_without_transient(run_root, tmp_path)
    with FrameStore(d / "frames.h5") as s:
        gt = load_groundtruth(default_gt_dir(s.attrs, "s0"), s)
        (d / "transient").mkdir()
        frames, rgbs = [], []
        for f in s:
            alpha = gt.transient(f.index).astype(np.float32)
            OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                         {"Y": alpha}).write(str(d / "transient" / f"{f.index:04d}.exr"))
            frames.append(f.index)
            rgbs.append(f.rgb)
        with h5py.File(d / "transient_renders.h5", "w") as h:
            h["frame_index"] = np.asarray(frames, np.int64)
            h["alpha"] = np.full((len(frames), s.height, s.width), 255, np.uint8)
            h["rgb"] = np.stack(rgbs)
        m = evaluate_sequence(d, gt_dir=gt.root)
    assert m["images"]["composite_vs_observed"]["psnr_db"] == pytest.approx(100.0)
    assert m["images"]["composite_vs_observed"]["ssim"] == pytest.approx(1.0)
    tm = m["transient_masks"]
    assert tm["available"]
    assert tm["no_flush"]["iou"] == pytest.approx(1.0) and tm["no_flush"]["f1"] == pytest.approx(1.0)
    assert tm["no_flush"]["n_frames"] == 13 and tm["all"]["n_frames"] == 16


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "endomd_batch", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_evaluate_command_on_an_output_root_writes_the_summary(run_root):
    r = _cli("evaluate", run_root)
    assert r.returncode == 0, r.stderr
    assert "ATE (mm)" in r.stdout and "mean ± std" in r.stdout
    lines = (run_root / "summary.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in lines[1:]] == ["s0", "mean", "std"]


def test_evaluate_command_bad_input_is_one_line_and_exit_2(run_root, tmp_path):
    d = tmp_path / "broken"
    d.mkdir()
    (d / "frames.csv").write_text((run_root / "s0" / "frames.csv").read_text())
    (d / "trajectory.txt").write_text("0 1 2\n")
    r = _cli("evaluate", d)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == \
        f"error: {d / 'trajectory.txt'}: line 1: expected 8 values, found 3"
    assert "Traceback" not in r.stderr
    r = _cli("evaluate", tmp_path / "missing")
    assert r.returncode == 2 and "output folder not found" in r.stderr
