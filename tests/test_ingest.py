import hashlib
import os
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import xxhash
from seqfactory import PLANE_SLOPE, PLANE_Z0_MM, STEP_MM, write_plane_sequence

from endomd_batch.config import IngestSettings
from endomd_batch.data.c3vd import discover_sequence, read_poses
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import FrameRange, ingest_sequence
from endomd_batch.errors import InputError

SMALL = IngestSettings(width_px=60, height_px=48, workers=2)


def _plane_error(store: FrameStore, pos: int) -> np.ndarray:
    f = store.frame(pos)
    K = store.K
    vv, uu = np.mgrid[0 : store.height, 0 : store.width]
    x = (uu - K[0, 2]) / K[0, 0] * f.depth
    zw = f.depth + STEP_MM * f.index
    return (zw - (PLANE_Z0_MM + PLANE_SLOPE * x))[f.valid]


def test_ingest_writes_a_store_whose_geometry_matches_the_scene(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=5, width=160, height=128)
    res = ingest_sequence(seq, tmp_path / "s.h5", SMALL)
    assert not res.skipped and res.n_frames == 5
    with FrameStore(tmp_path / "s.h5") as s:
        assert len(s) == 5 and (s.width, s.height) == (60, 48)
        assert s.frame(0).rgb.dtype == np.uint8 and s.frame(0).depth.dtype == np.float32
        assert s.frame(3).valid.mean() > 0.99
        for pos in range(5):
            assert np.abs(_plane_error(s, pos)).max() < 0.02  # mm
        np.testing.assert_allclose(s.poses_gt[:, 2, 3], STEP_MM * np.arange(5))
        a = s.attrs
        assert a["sequence_id"] == "plane_000" and a["source_layout"] == "c3vdv2"
        assert len(a["input_content_hash"]) == 64
        assert a["ingest_params"]["settings"]["width_px"] == 60


def test_content_hash_is_the_recorded_method_over_the_source_files(tmp_path):
    """input_content_hash (which the store hash and every later stage's skip test follow) is
    blake2b-256 of the intrinsics, the pose file and each frame's xxh3-128 file digests, as its
    recorded method says; one code of one depth pixel changes it."""
    seq = write_plane_sequence(tmp_path / "root", n=3)
    files = discover_sequence(seq)
    h = hashlib.blake2b(digest_size=32)
    h.update((seq.parent / "camera_intrinsics.txt").read_bytes())
    h.update(files.pose_path.read_bytes())
    for i in files.frame_ids:
        h.update(xxhash.xxh3_128_digest(files.rgb[i].read_bytes()))
        h.update(xxhash.xxh3_128_digest(files.depth[i].read_bytes()))
    ingest_sequence(seq, tmp_path / "s.h5", SMALL)
    with FrameStore(tmp_path / "s.h5") as s:
        a = s.attrs
    assert a["input_content_hash"] == h.hexdigest()
    method = a["input_content_hash_method"]
    assert "xxh3-128" in method and "blake2b-256" in method
    code = cv2.imread(str(files.depth[1]), cv2.IMREAD_UNCHANGED)
    code[10, 10] += 1
    cv2.imwrite(str(files.depth[1]), code)
    ingest_sequence(seq, tmp_path / "s.h5", SMALL)
    with FrameStore(tmp_path / "s.h5") as s:
        assert s.attrs["input_content_hash"] != a["input_content_hash"]


def test_second_ingest_is_skipped_until_input_or_parameters_change(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=4)
    out = tmp_path / "s.h5"
    assert not ingest_sequence(seq, out, SMALL).skipped
    assert ingest_sequence(seq, out, SMALL).skipped
    assert not ingest_sequence(seq, out, SMALL.model_copy(update={"width_px": 40, "height_px": 32})).skipped
    rgb = seq / "rgb" / "0002.png"
    os.utime(rgb, ns=(rgb.stat().st_atime_ns, rgb.stat().st_mtime_ns + 10**9))
    assert not ingest_sequence(seq, out, SMALL.model_copy(update={"width_px": 40, "height_px": 32})).skipped


def test_frame_range_and_stride_keep_original_indices(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=9, width=160, height=128)
    ingest_sequence(seq, tmp_path / "s.h5", SMALL, frames=FrameRange.parse("1:8:3"))
    with FrameStore(tmp_path / "s.h5") as s:
        assert s.frame_index.tolist() == [1, 4, 7]
        np.testing.assert_allclose(s.poses_gt[:, 2, 3], STEP_MM * np.array([1, 4, 7]))
        assert np.abs(_plane_error(s, 2)).max() < 0.02


def test_v1_flat_layout_with_unpadded_names(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=4, layout="v1", padded=False, width=160, height=128)
    files = discover_sequence(seq)
    assert files.layout == "c3vd_v1" and files.frame_ids == (0, 1, 2, 3)
    ingest_sequence(seq, tmp_path / "s.h5", SMALL)
    with FrameStore(tmp_path / "s.h5") as s:
        assert np.abs(_plane_error(s, 3)).max() < 0.02


def test_pose_file_is_read_column_major(tmp_path):
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [1, 2, 3]
    p = tmp_path / "pose.txt"
    p.write_text(",".join(str(x) for x in T.T.ravel()) + "\n")
    np.testing.assert_allclose(read_poses(p)[0], T)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda s: (s / "rgb" / "0002.png").unlink(), "missing RGB for frames 2 \\(1 of 5 selected\\)"),
        (lambda s: (s / "depth" / "0001_depth.tiff").unlink(), "missing depth for frames 1"),
        (lambda s: (s / "rgb" / "0001.png").write_bytes(b"\x89PNG garbage"), "corrupt"),
        (lambda s: (s / "depth" / "0003_depth.tiff").write_bytes(b"II*\x00 broken"), "corrupt"),
        (lambda s: (s / "pose.txt").write_text("1,0,0\n"), "expected 16 numbers"),
        (lambda s: (s / "pose.txt").write_text((",".join(["1"] * 16) + "\n") * 5), "not a rigid"),
        (lambda s: (s / "pose.txt").write_text("a" + (s / "pose.txt").read_text()[1:]), "not a number"),
        (lambda s: (s / "pose.txt").write_text("\n".join((s / "pose.txt").read_text().splitlines()[:3])), "has 3 poses: no pose for frames 3, 4"),
        (lambda s: [p.unlink() for p in (s / "depth").iterdir()], "has no depth"),
    ],
)
def test_bad_input_fails_with_a_named_file_and_leaves_no_store(tmp_path, mutate, match):
    seq = write_plane_sequence(tmp_path / "root", n=5)
    mutate(seq)
    out = tmp_path / "out" / "s.h5"
    with pytest.raises(InputError, match=match) as e:
        ingest_sequence(seq, out, SMALL)
    assert e.value.path is not None and str(seq) in str(e.value.path)
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_depth_size_mismatch_is_named(tmp_path):
    import cv2

    seq = write_plane_sequence(tmp_path / "root", n=3)
    cv2.imwrite(str(seq / "depth" / "0001_depth.tiff"), np.zeros((10, 12), np.uint16))
    with pytest.raises(InputError, match=r"0001_depth.tiff: depth is 12x10 but its RGB frame is 80x64"):
        ingest_sequence(seq, tmp_path / "s.h5", SMALL)
    assert not (tmp_path / "s.h5").exists()


def test_interrupted_ingest_keeps_the_previous_store(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=4)
    out = tmp_path / "s.h5"
    ingest_sequence(seq, out, SMALL)
    before = out.read_bytes()
    (seq / "rgb" / "0003.png").write_bytes(b"broken")
    with pytest.raises(InputError):
        ingest_sequence(seq, out, SMALL, force=True)
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "endomd_batch", *args], capture_output=True, text=True, cwd=cwd
    )


def test_cli_bad_input_is_one_line_exit_2_no_traceback(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=3)
    (seq / "rgb" / "0001.png").write_bytes(b"not a png")
    r = _cli("ingest", str(seq), str(tmp_path / "s.h5"), "--width", "40", "--height", "32")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "0001.png" in lines[0] and "corrupt" in lines[0]
    assert "Traceback" not in r.stderr


def test_cli_unknown_config_key(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=3)
    r = _cli("ingest", str(seq), str(tmp_path / "s.h5"), "--set", "ingest.widht_px=3")
    assert r.returncode == 2 and "unknown key 'ingest.widht_px'" in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_ingest_reads_intrinsics_from_dataset_root(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=3)
    r = _cli("ingest", str(seq), str(tmp_path / "s.h5"), "--width", "40", "--height", "32",
             "--frames", "0:3:2")
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "s.h5") as f:
        assert f["rgb"].shape == (2, 32, 40, 3)


def test_atomic_writes_respect_the_umask(tmp_path):
    from endomd_batch.atomic import write_text_atomic

    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("compression", ["lz4", "gzip", "none"])
def test_every_chunk_compression_reads_back_identically(tmp_path, compression):
    seq = write_plane_sequence(tmp_path / "root", n=3, width=160, height=128)
    ref = tmp_path / "ref.h5"
    ingest_sequence(seq, ref, SMALL.model_copy(update={"compression": "none"}))
    out = tmp_path / "s.h5"
    ingest_sequence(seq, out, SMALL.model_copy(update={"compression": compression}))
    with FrameStore(ref) as a, FrameStore(out) as b:
        for i in range(3):
            fa, fb = a.frame(i), b.frame(i)
            assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)
            assert np.array_equal(fa.valid, fb.valid)
    with h5py.File(out) as f:
        assert (f["rgb"].compression == "gzip") == (compression == "gzip")
