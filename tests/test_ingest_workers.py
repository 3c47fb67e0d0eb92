"""The ingest thread count changes the speed, not the store: it must neither re-ingest nor,
through the store hash, rerun the SLAM, export and evaluation (issue 13)."""

import hashlib
import json

from seqfactory import write_plane_sequence

from endomd_batch.config import IngestSettings
from endomd_batch.data.framestore import FrameStore
from endomd_batch.data.ingest import ingest_sequence
from endomd_batch.fingerprints import store_hash
from endomd_batch.stage_config import stage_config_hash

SETTINGS = IngestSettings(width_px=60, height_px=48)


def _attrs(path):
    with FrameStore(path) as s:
        return s.attrs


def test_another_thread_count_reuses_the_store(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=4)
    out = tmp_path / "s.h5"
    assert not ingest_sequence(seq, out, SETTINGS.model_copy(update={"workers": 2})).skipped
    assert ingest_sequence(seq, out, SETTINGS.model_copy(update={"workers": 1})).skipped
    assert ingest_sequence(seq, out, SETTINGS.model_copy(update={"workers": 3})).skipped
    # a setting that changes the content still re-ingests
    assert not ingest_sequence(seq, out, SETTINGS.model_copy(update={"workers": 3,
                                                                     "width_px": 40})).skipped


def test_stores_written_with_other_thread_counts_hash_alike(tmp_path):
    seq = write_plane_sequence(tmp_path / "root", n=4)
    hashes = set()
    for workers in (0, 1, 3):
        path = tmp_path / f"w{workers}.h5"
        ingest_sequence(seq, path, SETTINGS.model_copy(update={"workers": workers}))
        a = _attrs(path)
        assert a["ingest_params"]["settings"]["workers"] == workers  # recorded as it ran
        hashes.add((store_hash(a), a["input_fingerprint"]))
    assert len(hashes) == 1
    ingest = {k: {"ingest": SETTINGS.model_dump(mode="json") | {"workers": k}} for k in (0, 4)}
    assert stage_config_hash("ingest", ingest[0]) == stage_config_hash("ingest", ingest[4])
    other = {"ingest": SETTINGS.model_dump(mode="json") | {"width_px": 40}}
    assert stage_config_hash("ingest", other) != stage_config_hash("ingest", ingest[0])


def test_stores_made_before_the_fix_with_the_default_thread_count_stay_valid(tmp_path):
    """A store written with the default `workers: 0` keeps the store hash the code before the
    fix gave it (sha256 of its content hash and its recorded parameters), so its SLAM, export
    and evaluation results are not redone."""
    seq = write_plane_sequence(tmp_path / "root", n=3)
    path = tmp_path / "s.h5"
    ingest_sequence(seq, path, SETTINGS)
    a = _attrs(path)
    before = hashlib.sha256(json.dumps({"content": a["input_content_hash"],
                                        "params": a["ingest_params"]},
                                       sort_keys=True, default=str).encode()).hexdigest()
    assert store_hash(a) == before


def test_the_hashes_see_the_default_thread_count():
    """Stores made before `workers` left the hashes were made with the default and keep their
    hash only while the value the hashes see is that default."""
    from endomd_batch.fingerprints import INGEST_CONTENT_NEUTRAL

    assert INGEST_CONTENT_NEUTRAL == {"workers": IngestSettings().workers}
