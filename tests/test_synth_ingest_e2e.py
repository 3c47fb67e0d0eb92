"""Synthetic sequence → ingest: the conventions (depth units, K, pose direction) hold end to end."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from endomd_batch.config import IngestSettings
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence


def reprojection_dz(store: FrameStore, i: int, j: int) -> np.ndarray:
    """|Δz| of frame i's valid depth moved into frame j and compared with frame j's depth there.

    Frame j's depth is sampled bilinearly where all four neighbours are valid, so the check
    measures the conventions (units, K, pose direction), not the pixel grid.
    """
    K = store.K
    fi, fj = store.frame(i), store.frame(j)
    v, u = np.nonzero(fi.valid)
    z = fi.depth[v, u].astype(np.float64)
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    T = np.linalg.inv(store.poses_gt[j]) @ store.poses_gt[i]
    q = pc @ T[:3, :3].T + T[:3, 3]
    q = q[q[:, 2] > 1e-6]
    uj = (K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(np.float32)[:, None]
    vj = (K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(np.float32)[:, None]
    d = cv2.remap(fj.depth, uj, vj, cv2.INTER_LINEAR, borderValue=0)[:, 0]
    ok = cv2.remap(fj.valid.astype(np.float32), uj, vj, cv2.INTER_LINEAR, borderValue=0)[:, 0]
    ok = ok > 0.999
    return np.abs(d[ok] - q[ok, 2])


@pytest.fixture(scope="module")
def synth_store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    spec = SynthSpec(name="e2e", frames=24, width=337, height=270, seed=3, flush_count=1,
                     flush_frames=4)
    generate_sequence(root, spec)
    store = root / "e2e.h5"
    ingest_sequence(root / "e2e", store, IngestSettings(width_px=168, height_px=135))
    return store


def test_ingested_depth_reprojects_into_a_later_frame(synth_store):
    with FrameStore(synth_store) as s:
        assert s.poses_gt is not None and len(s) == 24
        meds = []
        for i in (0, 5, 10, 16):
            dz = reprojection_dz(s, i, i + 3)
            assert dz.size > 0.4 * s.width * s.height
            meds.append(np.median(dz))
        # the bar is 0.1 mm; exact conventions give ≈ 0.001 mm
        assert max(meds) < 0.01, meds


def test_wrong_pose_direction_would_be_caught(synth_store):
    """The same check with world-to-camera misread as camera-to-world fails clearly."""
    with FrameStore(synth_store) as s:
        good = np.median(reprojection_dz(s, 0, 6))
        s.poses_gt = np.linalg.inv(s.poses_gt)
        bad = np.median(reprojection_dz(s, 0, 6))
    assert bad > 5 * max(good, 0.01)


def test_synthetic_tags_reach_the_store(synth_store):
    with FrameStore(synth_store) as s:
        assert "water on lens" in s.attrs["tags"]
