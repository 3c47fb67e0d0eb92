from pathlib import Path

import numpy as np
import pytest

from endomd_batch.config import IngestSettings
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.data.synth import SynthSpec, generate_sequence
from endomd_batch.geometry.procrustes import robust_procrustes
from endomd_batch.matching.base import Matcher, MatchImage, matcher_key
from endomd_batch.matching.cache import CachedMatcher
from endomd_batch.matching.dis import DISMatcher


@pytest.fixture(scope="module")
def clean_store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("m")
    generate_sequence(root, SynthSpec(name="m", frames=12, width=337, height=270, seed=5,
                                      drops=False, debris=False, flush_count=0))
    ingest_sequence(root / "m", root / "m.h5", IngestSettings(width_px=168, height_px=135))
    return root / "m.h5"


def _lift(uv, frame, K):
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    z = frame.depth[v, u]
    p = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    return p, frame.valid[v, u]


def test_dis_matches_recover_the_true_relative_pose(clean_store):
    m = DISMatcher()
    assert isinstance(m, Matcher)
    with FrameStore(clean_store) as s:
        fr, fc = s.frame(2), s.frame(6)
        mm = m.match(MatchImage(2, fr.rgb), MatchImage(6, fc.rgb))
        assert len(mm) > 0.8 * mm.n_attempted
        A, oka = _lift(mm.uv_cur, fc, s.K)
        B, okb = _lift(mm.uv_ref, fr, s.K)
        ok = oka & okb
        fit = robust_procrustes(A[ok], B[ok], mm.conf[ok], huber_mm=0.5, iterations=5)
        T_true = np.linalg.inv(s.poses_gt[2]) @ s.poses_gt[6]
        step = np.linalg.norm(T_true[:3, 3])
        assert step > 0.4  # the test is meaningful: the camera moved
        assert np.linalg.norm(fit.T[:3, 3] - T_true[:3, 3]) < 0.25 * step


def test_descriptor_is_normalised_and_prefers_nearby_frames(clean_store):
    m = DISMatcher()
    with FrameStore(clean_store) as s:
        d = [m.descriptor(MatchImage(i, s.frame(i).rgb)) for i in range(len(s))]
    assert np.allclose([np.linalg.norm(x) for x in d], 1.0, atol=1e-5)
    sims = [float(d[0] @ x) for x in d]
    assert sims[1] > sims[-1]


def test_cache_is_hit_on_rerun_and_keyed_by_settings(clean_store, tmp_path):
    store = tmp_path / "frames.h5"
    store.write_bytes(clean_store.read_bytes())
    with FrameStore(store) as s:
        imgs = [MatchImage(i, s.frame(i).rgb) for i in range(3)]
    first = CachedMatcher.open(DISMatcher(), store, "hashA")
    a = first.match(imgs[0], imgs[1])
    first.descriptor(imgs[2])
    first.close()
    assert first.computed_pairs == 1
    again = CachedMatcher.open(DISMatcher(), store, "hashA")
    b = again.match(imgs[0], imgs[1])
    again.descriptor(imgs[2])
    assert again.computed_pairs == 0 and again.computed_descriptors == 0
    np.testing.assert_array_equal(a.uv_ref, b.uv_ref)
    again.close()
    # another frame store content or other settings → recomputed
    other = CachedMatcher.open(DISMatcher(), store, "hashB")
    other.match(imgs[0], imgs[1])
    assert other.computed_pairs == 1
    other.close()
    assert matcher_key(DISMatcher(grid_step_px=3)) != matcher_key(DISMatcher())


def test_damaged_cache_is_rebuilt(clean_store, tmp_path):
    store = tmp_path / "frames.h5"
    store.write_bytes(clean_store.read_bytes())
    cm = CachedMatcher.open(DISMatcher(), store, "h")
    path = cm.cache.path
    cm.close()
    path.write_bytes(b"truncated garbage")
    with FrameStore(store) as s:
        imgs = [MatchImage(i, s.frame(i).rgb) for i in range(2)]
    cm = CachedMatcher.open(DISMatcher(), store, "h")
    cm.match(imgs[0], imgs[1])
    assert cm.computed_pairs == 1
    cm.close()


def test_every_dis_setting_keys_the_cache():
    # the cache key is built from settings_dict: a constructor argument it left out would let a
    # cache made with another value answer (every field but the name changes the matches)
    import dataclasses

    base = matcher_key(DISMatcher())
    # named here, not derived from the dataclass as settings_dict is: a field added to the
    # matcher must be decided on (keys the cache or not) by whoever adds it
    assert sorted(DISMatcher().settings_dict()) == [
        "clahe_clip", "clahe_tiles", "descriptor_bins", "descriptor_cells", "fb_max_px",
        "fb_sigma_px", "grid_step_px", "preset"]
    for f in dataclasses.fields(DISMatcher):
        if not f.init or f.name == "name":
            continue
        other = "fast" if f.name == "preset" else type(f.default)(f.default * 2 + 1)
        assert matcher_key(DISMatcher(**{f.name: other})) != base, f.name
