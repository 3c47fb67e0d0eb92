"""Real recordings as users have them: partial and subsampled folders, pose files longer than the
frames present, decoders that warn (issue 15 items 1 and 3)."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from seqfactory import STEP_MM, write_plane_sequence

from endomd_batch.config import IngestSettings
from endomd_batch.data import c3vd
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import FrameRange, ingest_sequence
from endomd_batch.errors import InputError

SMALL = IngestSettings(width_px=60, height_px=48, workers=2)


def _keep_only(seq: Path, keep: set[int]) -> None:
    for sub in ("rgb", "depth"):
        for p in (seq / sub).iterdir():
            if int(p.name.split("_")[0].split(".")[0]) not in keep:
                p.unlink()


def _longer_pose_file(seq: Path, extra: int) -> None:
    lines = (seq / "pose.txt").read_text().splitlines()
    T = np.eye(4)
    for k in range(extra):
        T[2, 3] = STEP_MM * (len(lines) + k)
        lines.append(",".join(repr(float(x)) for x in T.T.ravel()))
    (seq / "pose.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture
def every_tenth(tmp_path) -> Path:
    """Frames 0, 10, 20, 30 of a 31-frame recording; pose.txt covers 40 frames."""
    seq = write_plane_sequence(tmp_path / "root", n=31, width=160, height=128)
    _keep_only(seq, {0, 10, 20, 30})
    _longer_pose_file(seq, 9)
    return seq


@pytest.mark.parametrize("frames", [None, "0:40:10", "0:31:10", "::10", "10::10"])
def test_a_subsampled_folder_ingests_with_its_original_indices(tmp_path, every_tenth, frames):
    rng = None if frames is None else FrameRange.parse(frames)
    ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL, frames=rng)
    want = [10, 20, 30] if frames == "10::10" else [0, 10, 20, 30]
    with FrameStore(tmp_path / "s.h5") as s:
        assert s.frame_index.tolist() == want
        # line i of pose.txt is frame i's pose, whatever else is missing
        np.testing.assert_allclose(s.poses_gt[:, 2, 3], STEP_MM * np.array(want))
        assert [s.frame(p).index for p in range(len(s))] == want
        assert s.frame(len(s) - 1).valid.mean() > 0.99


def test_a_selection_that_hits_missing_frames_names_the_first_few_and_the_count(tmp_path,
                                                                               every_tenth):
    with pytest.raises(InputError, match=r"missing RGB for frames 5, 15, 25 \(3 of 7 selected\)"):
        ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL, frames=FrameRange.parse("0:31:5"))
    with pytest.raises(InputError, match=r"missing RGB for frames 1, 2, 3, 4, 5 … \(27 of 31 "):
        ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL, frames=FrameRange.parse("0:31"))
    # a stop past the last frame present counts against the recording's length (the pose file)
    with pytest.raises(InputError, match=r"missing RGB for frames 31, 32, 33, 34, 35 … \(9 of 10 "):
        ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL, frames=FrameRange.parse("30:100"))
    assert not (tmp_path / "s.h5").exists()


def test_missing_depth_and_missing_poses_of_selected_frames_are_named(tmp_path, every_tenth):
    (every_tenth / "depth" / "0020_depth.tiff").unlink()
    with pytest.raises(InputError, match=r"depth: missing depth for frames 20 \(1 of 4 selected\)"):
        ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL)
    # frames that are not selected may lack anything
    ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL, frames=FrameRange.parse("0:20:10"))
    (every_tenth / "pose.txt").write_text(
        "\n".join((every_tenth / "pose.txt").read_text().splitlines()[:25]) + "\n")
    with pytest.raises(InputError, match=r"pose.txt: has 25 poses: no pose for frames 30 "):
        ingest_sequence(every_tenth, tmp_path / "s.h5", SMALL, frames=FrameRange.parse("0:31:30"))


def test_a_gap_in_a_full_recording_is_still_an_error(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=6)
    (seq / "rgb" / "0003.png").unlink()
    (seq / "depth" / "0003_depth.tiff").unlink()
    with pytest.raises(InputError, match=r"missing RGB for frames 3 \(1 of 6 selected\)"):
        ingest_sequence(seq, tmp_path / "s.h5", SMALL)


@pytest.mark.slow
def test_a_subsampled_folder_runs_end_to_end_with_original_indices(tmp_path):
    """Ingest + SLAM of a folder that holds every 3rd frame: trajectory.txt, frames.csv, the
    ground truth trajectory and the transient EXR names all carry the original indices."""
    from evaluate_helpers import OVERRIDES

    from endomd_batch.config import load_config
    from endomd_batch.data.synth import SynthSpec, generate_sequence
    from endomd_batch.export.tum import read_tum
    from endomd_batch.job.slam_stage import run_slam_stage

    generate_sequence(tmp_path / "data", SynthSpec(name="sub", frames=16, width=200, height=160,
                                                   seed=5, flush_count=1, flush_frames=3))
    seq = tmp_path / "data" / "sub"
    want = list(range(0, 16, 3))
    _keep_only(seq, set(want))
    out = tmp_path / "out"
    ingest_sequence(seq, out / "frames.h5", IngestSettings(width_px=84, height_px=67))
    run_slam_stage(out / "frames.h5", out, load_config(None, OVERRIDES))
    for name in ("trajectory.txt", "trajectory_gt.txt"):
        assert [int(round(t)) for t in read_tum(out / name)[0]] == want
    rows = (out / "frames.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == want
    exr = sorted(p.name for p in (out / "transient").glob("*.exr"))
    assert exr == [f"{i:04d}.exr" for i in want]  # one per processed frame, by original index


# --- quiet decoders -----------------------------------------------------------------------


def _stderr_lines(r: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in r.stderr.splitlines() if ln.strip()]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "endomd_batch", *args], capture_output=True,
                          text=True, timeout=300)


def _tiffs_with_a_null_byte_in_the_description(seq: Path) -> Path:
    """Rewrite every depth TIFF the way C3VD's writer leaves them: ImageDescription holds a NUL."""
    for p in sorted((seq / "depth").iterdir()):
        tifffile.imwrite(p, cv2.imread(str(p), cv2.IMREAD_UNCHANGED),
                         description="TinyTIFFWriter\x00 1.1",
                         metadata=None)
    return p


def test_tiffs_that_make_libtiff_warn_ingest_without_a_line_of_decoder_output(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=3)
    one = _tiffs_with_a_null_byte_in_the_description(seq)
    # control: OpenCV itself does warn on these files (from C++, on fd 2)
    probe = subprocess.run(
        [sys.executable, "-c", "import cv2, sys; cv2.imread(sys.argv[1], cv2.IMREAD_UNCHANGED)",
         str(one)], capture_output=True, text=True, timeout=60)
    if "ImageDescription" not in probe.stderr:
        pytest.skip("this OpenCV build does not warn on a NUL in ImageDescription")
    r = _cli("ingest", str(seq), str(tmp_path / "s.h5"), "--width", "40", "--height", "32")
    assert r.returncode == 0, r.stderr
    lines = _stderr_lines(r)
    assert len(lines) == 1 and "3 frames in" in lines[0], lines
    with FrameStore(tmp_path / "s.h5") as s:
        assert s.frame(2).valid.mean() > 0.99


def test_a_truncated_png_is_one_line_of_ours(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=3)
    png = seq / "rgb" / "0001.png"
    data = png.read_bytes()
    png.write_bytes(data[: len(data) // 2])
    r = _cli("ingest", str(seq), str(tmp_path / "s.h5"), "--width", "40", "--height", "32")
    assert r.returncode == 2
    lines = _stderr_lines(r)
    assert len(lines) == 1, lines
    assert lines[0] == f"error: {png}: corrupt or unreadable image"
    assert not (tmp_path / "s.h5").exists()


def test_quiet_decoding_restores_the_log_level_and_still_fails_on_corrupt_bytes(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=1)
    tiff = _tiffs_with_a_null_byte_in_the_description(seq)
    before = cv2.utils.logging.getLogLevel()
    code = c3vd.decode_depth_raw(tiff.read_bytes(), tiff)
    assert code.dtype == np.uint16 and code.shape == (64, 80)
    assert cv2.utils.logging.getLogLevel() == before
    with pytest.raises(InputError, match="corrupt or unreadable depth image"):
        c3vd.decode_depth_raw(tiff.read_bytes()[:200], tiff)
    assert cv2.utils.logging.getLogLevel() == before


@pytest.mark.parametrize("mutate, match", [
    (lambda s: (s / "rgb" / "0005.png").write_bytes(b"\x89PNG broken"), r"0005.png: corrupt"),
    (lambda s: cv2.imwrite(str(s / "rgb" / "0007.png"), np.zeros((40, 50, 3), np.uint8)),
     r"0007.png: frame size 50x40 differs from 80x64"),
    (lambda s: (s / "depth" / "0000_depth.tiff").write_bytes(b"II*\x00 broken"),
     r"0000_depth.tiff: corrupt"),
])
def test_a_bad_frame_inside_the_pipeline_fails_with_its_name_and_no_hang(tmp_path, mutate, match):
    """Corner-mask frames (here 0 and 11) are decoded first and the pool decodes ahead while the
    mask is made: a bad frame among either fails the ingest with its name, the other workers
    stop, and no store is left."""
    seq = write_plane_sequence(tmp_path / "root", n=12)
    mutate(seq)
    settings = SMALL.model_copy(update={"fov_mask_frames": 2})
    with pytest.raises(InputError, match=match):
        ingest_sequence(seq, tmp_path / "out" / "s.h5", settings)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
