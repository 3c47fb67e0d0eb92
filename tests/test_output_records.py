"""Outputs verified against the ledger: records (size + sha256), the schema-2 migration,
`status --verify`, and a rerun that redoes the stage owning a damaged file (slow part: a real
one-sequence cohort)."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from cohortfactory import assert_same_outputs, make_dataset, write_cohort

from endomd_batch.batch.ledger import SCHEMA_VERSION, Ledger, WorkerId
from endomd_batch.fingerprints import file_sha256
from endomd_batch.job.records import OutputRecord, record, verify, verify_cohort

ENV = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", COLUMNS="250")

# the schema-2 ledger as `process` wrote it before output records (commit 0a71b5d)
_SCHEMA_2 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE jobs (
    seq_id TEXT NOT NULL, stage TEXT NOT NULL, seq_order INTEGER NOT NULL,
    stage_order INTEGER NOT NULL, state TEXT NOT NULL, outcome TEXT,
    attempts INTEGER NOT NULL DEFAULT 0, max_attempts INTEGER NOT NULL DEFAULT 3,
    worker TEXT, device TEXT, host TEXT, pid INTEGER,
    claimed_at REAL, heartbeat_at REAL, finished_at REAL, seconds REAL,
    error TEXT, note TEXT, input_hash TEXT, config_hash TEXT, n_frames INTEGER,
    spec TEXT NOT NULL, PRIMARY KEY (seq_id, stage));
CREATE TABLE runs (run_id TEXT PRIMARY KEY, host TEXT, pid INTEGER, executor TEXT,
    started_at REAL, heartbeat_at REAL, finished_at REAL);
CREATE TABLE events (id INTEGER PRIMARY KEY AUTOINCREMENT, at REAL NOT NULL, seq_id TEXT,
    stage TEXT, event TEXT NOT NULL, worker TEXT, detail TEXT);
INSERT INTO meta VALUES ('schema_version', '2');
INSERT INTO jobs (seq_id, stage, seq_order, stage_order, state, outcome, attempts, input_hash,
    config_hash, spec) VALUES ('a', 'slam', 0, 2, 'done', 'ran', 1, 'ih', 'ch', '{}');
"""


def _worker() -> WorkerId:
    return WorkerId.this_process("w", "cpu")


def test_a_schema_2_ledger_is_migrated_and_keeps_its_jobs(tmp_path):
    path = tmp_path / "ledger.sqlite"
    db = sqlite3.connect(path)
    db.executescript(_SCHEMA_2)
    db.close()
    with Ledger(path) as led:
        (row,) = led.jobs()
        assert (row.seq_id, row.state, row.input_hash, row.repair) == ("a", "done", "ih", None)
        assert led.outputs("a", "slam") == ()  # nothing recorded yet: the next rerun records
        assert [e["detail"] for e in led.events("migrated")] == [f"schema 2 -> {SCHEMA_VERSION}"]
        led.enqueue("r", [("a", "slam", 0, 2, {})], max_attempts=1)
        c = led.claim(_worker(), ["a"])
        assert (c.input_hash, c.outputs) == ("ih", ())
        out = (OutputRecord("trajectory.txt", 12, "ab" * 32),)
        led.finish(c, _worker(), "done", "unchanged", 0.0, "ih", "ch", outputs=out)
        assert led.outputs("a", "slam") == out
    with Ledger(path) as led:  # reopened: migrated once, not again
        assert len(led.events("migrated")) == 1


def test_records_come_back_with_the_claim_and_outlive_a_failed_retry(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        led.enqueue("r", [("a", "export", 0, 3, {})], max_attempts=3)
        w = _worker()
        c = led.claim(w, ["a"])
        out = (OutputRecord("mesh.ply", 5, "cd" * 32),)
        led.finish(c, w, "done", "ran", 1.0, "i", "c", outputs=out, repair="redone: mesh.ply missing")
        assert led.jobs()[0].repair == "redone: mesh.ply missing"
        led.enqueue("r2", [("a", "export", 0, 3, {})], max_attempts=3)
        c = led.claim(w, ["a"])
        assert c.outputs == out and c.recorded["outputs"] == [out[0].to_dict()]
        # a retry (here: its worker was killed while it checked the files) still compares with
        # the last success; a file it replaced would no longer match the record
        led.fail(c, w, "worker died", 0.1)
        c = led.claim(w, ["a"])
        assert (c.attempt, c.input_hash, c.outputs) == (2, "i", out)


def test_verify_names_missing_truncated_and_altered_files(tmp_path):
    out = tmp_path / "seq"
    (out / "transient").mkdir(parents=True)
    (out / "trajectory.txt").write_text("0 0 0 0 0 0 0 1\n" * 50)
    (out / "static_gaussians.ply").write_bytes(bytes(range(256)) * 40)
    (out / "transient" / "0000.exr").write_bytes(b"exr" * 10)
    (out / "frames.h5").write_bytes(b"not the slam's")  # ingest's: not recorded for the slam
    recs = record("slam", out)
    assert [r.path for r in recs] == ["static_gaussians.ply", "trajectory.txt",
                                      "transient/0000.exr"]
    assert recs[0].sha256 == file_sha256(out / "static_gaussians.ply")
    assert verify(out, recs) == []
    with open(out / "static_gaussians.ply", "r+b") as fh:  # same size, one byte changed
        fh.seek(1000)
        fh.write(b"\xff")
    (out / "trajectory.txt").write_text("0 0 0 0 0 0 0 1\n")  # truncated
    (out / "transient" / "0000.exr").unlink()
    damage = {d.path: d.problem for d in verify(out, recs)}
    assert damage == {"static_gaussians.ply": "content differs from the ledger's (same size)",
                      "trajectory.txt": "size 16 B, recorded 800 B",
                      "transient/0000.exr": "missing"}
    checked, problems = verify_cohort([("s", "slam", out, recs, None), ("s", "match", out, (), None),
                                       ("s", "export", out, (), None)])
    assert checked == 3 and len(problems) == 4
    assert "no output records" in problems[-1].problem  # export wrote files, none recorded
    no_mesh = {"export": {"mesh": False}}  # an export with the mesh off writes nothing
    assert verify_cohort([("s", "export", out, (), no_mesh)]) == (0, [])


def _status(root: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "endomd_batch", "status", str(root), *args],
                          capture_output=True, text=True, env=ENV, timeout=120)


def _process(manifest: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "endomd_batch", "process", str(manifest),
                           "--workers", "1"], capture_output=True, text=True, env=ENV,
                          timeout=300)


def _jobs(root: Path) -> dict[str, sqlite3.Row]:
    db = sqlite3.connect(root / "ledger.sqlite")
    db.row_factory = sqlite3.Row
    try:
        return {r["stage"]: r for r in db.execute("SELECT * FROM jobs")}
    finally:
        db.close()


@pytest.mark.slow
def test_damaged_outputs_are_found_and_redone_by_their_stage(tmp_path):
    make_dataset(tmp_path / "data", 1, frames=10)
    manifest = write_cohort(tmp_path, tmp_path / "data", ["tiny_000"], out="out")
    root, seq = tmp_path / "out", tmp_path / "out" / "tiny_000"
    first = _process(manifest)
    assert first.returncode == 0, first.stderr[-2000:]
    ok = _status(root, "--verify")
    assert ok.returncode == 0 and "0 problems" in ok.stdout, ok.stdout + ok.stderr
    # the manifest `process` took is accepted for its output root
    by_manifest = _status(manifest, "--verify")
    assert by_manifest.returncode == 0 and by_manifest.stdout == ok.stdout, by_manifest.stderr
    table = _status(manifest)
    assert table.returncode == 0 and "refine" in table.stdout, table.stderr
    shutil.copytree(seq, tmp_path / "ref")

    # a truncated map (slam's: with the hindsight pass on, the online map is in online/) and a
    # mesh altered in place (export's): both named, nothing run
    ply = seq / "online" / "static_gaussians.ply"
    ply.write_bytes(ply.read_bytes()[:1000])
    with open(seq / "mesh.ply", "r+b") as fh:
        fh.seek(-8, os.SEEK_END)
        fh.write(b"\0" * 8)
    bad = _status(root, "--verify")
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith(f"error: {ply}: size 1000 B") and "tiny_000/slam" in lines[0]
    assert "mesh.ply: content differs" in lines[1]
    assert _jobs(root)["slam"]["repair"] is None  # --verify changed nothing

    res = _process(manifest)
    assert res.returncode == 0, res.stderr[-2000:]
    jobs = _jobs(root)
    assert jobs["slam"]["outcome"] == "ran"
    assert jobs["slam"]["repair"].startswith("redone: online/static_gaussians.ply size 1000 B")
    assert jobs["refine"]["outcome"] == "ran"  # its input changed (frames.csv's timings)
    assert "resumed after frame 9" in jobs["slam"]["note"]  # from its checkpoint, not frame 0
    assert "redone" not in jobs["slam"]["note"]  # the repair is kept once, in its own column
    # export reruns for its new input (frames.csv's timings) and says its mesh was damaged too
    assert jobs["export"]["repair"] == "redone: mesh.ply content differs from the ledger's (same size)"
    assert jobs["ingest"]["outcome"] == "unchanged" and jobs["match"]["outcome"] == "unchanged"
    assert "slam redone: online/static_gaussians.ply" in res.stderr  # the summary's note
    assert_same_outputs(tmp_path / "ref", seq)
    assert _status(root, "--verify").returncode == 0

    # a transient mask gone: the checkpoint cannot give frames before it, the SLAM starts over
    (seq / "online" / "transient" / "0002.exr").unlink()
    res = _process(manifest)
    assert res.returncode == 0, res.stderr[-2000:]
    slam = _jobs(root)["slam"]
    assert slam["repair"] == "redone: online/transient/0002.exr missing"
    assert "resumed" not in slam["note"] and "not resuming from it" in slam["note"]
    assert_same_outputs(tmp_path / "ref", seq)

    # the refined map truncated: the hindsight pass alone redoes it
    (seq / "static_gaussians.ply").write_bytes((seq / "static_gaussians.ply").read_bytes()[:999])
    res = _process(manifest)
    assert res.returncode == 0, res.stderr[-2000:]
    jobs = _jobs(root)
    assert jobs["refine"]["repair"].startswith("redone: static_gaussians.ply size 999 B")
    assert jobs["slam"]["outcome"] == "unchanged"
    assert_same_outputs(tmp_path / "ref", seq)

    # a store replaced by a stranger file of the same name: ingest rebuilds it
    (seq / "frames.h5").write_bytes(b"junk")
    res = _process(manifest)
    assert res.returncode == 0, res.stderr[-2000:]
    assert _jobs(root)["ingest"]["repair"].startswith("redone: frames.h5 size 4 B")
    assert _jobs(root)["ingest"]["note"] is None
    assert _jobs(root)["slam"]["outcome"] == "unchanged"  # the same frames: nothing downstream
    assert_same_outputs(tmp_path / "ref", seq)


@pytest.mark.slow
def test_verify_accepts_an_export_that_wrote_nothing_because_the_mesh_is_off(tmp_path):
    """export.mesh: false finishes the export job without files: nothing to record, so
    `status --verify` has nothing to report (it said 'no output records' and exited 1)."""
    make_dataset(tmp_path / "data", 1, frames=6)
    manifest = write_cohort(tmp_path, tmp_path / "data", ["tiny_000"], out="out",
                            extra={"overrides": {"export.mesh": False}})
    res = _process(manifest)
    assert res.returncode == 0, res.stderr[-2000:]
    assert not (tmp_path / "out" / "tiny_000" / "mesh.ply").exists()
    ok = _status(tmp_path / "out", "--verify")
    assert ok.returncode == 0 and "0 problems" in ok.stdout, ok.stdout + ok.stderr
    # the other stages' files are still checked
    (tmp_path / "out" / "tiny_000" / "trajectory.txt").write_text("0 0 0 0 0 0 0 1\n")
    bad = _status(tmp_path / "out", "--verify")
    assert bad.returncode == 1 and "trajectory.txt" in bad.stderr
    assert "no output records" not in bad.stderr


def test_a_rerun_trusts_an_unchanged_stat_and_verify_always_hashes(tmp_path):
    """The skip decision reads a stat per file; `status --verify` (full) hashes. A write moves
    the mtime, a replacement the inode: both are found without `full`. Only a file whose
    content changed with its size, mtime and inode reset on purpose gets past the stat — and
    `full` finds that too."""
    from endomd_batch.job.records import record, verify

    out = tmp_path / "seq"
    (out / "transient").mkdir(parents=True)
    (out / "mesh.ply").write_bytes(b"ply\n" + b"x" * 1000)
    (rec,) = record("export", out)
    assert rec.mtime_ns == (out / "mesh.ply").stat().st_mtime_ns and rec.inode
    assert verify(out, [rec]) == [] and verify(out, [rec], full=True) == []
    # written in place, same size: the mtime moves, the hash is compared
    st = (out / "mesh.ply").stat()
    with open(out / "mesh.ply", "r+b") as fh:
        fh.seek(10)
        fh.write(b"y")
    os.utime(out / "mesh.ply", ns=(st.st_atime_ns, st.st_mtime_ns + 1))
    assert [d.problem for d in verify(out, [rec])] == ["content differs from the ledger's "
                                                        "(same size)"]
    # the same bytes back but through a new file (a copy: new inode): hashed, and equal
    (out / "mesh.ply").write_bytes(b"ply\n" + b"x" * 1000)
    tmp = out / "copy.ply"
    tmp.write_bytes((out / "mesh.ply").read_bytes())
    os.replace(tmp, out / "mesh.ply")
    assert verify(out, [rec]) == []
    # content changed with size, mtime and inode forced back: past the stat, not past `full`
    (rec,) = record("export", out)
    st = (out / "mesh.ply").stat()
    with open(out / "mesh.ply", "r+b") as fh:
        fh.seek(10)
        fh.write(b"z")
    os.utime(out / "mesh.ply", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert verify(out, [rec]) == []
    assert [d.path for d in verify(out, [rec], full=True)] == ["mesh.ply"]
    # a record from before schema 4 (no stat) is always hashed
    old = OutputRecord(rec.path, rec.size, rec.sha256)
    assert [d.path for d in verify(out, [old])] == ["mesh.ply"]


def test_a_schema_3_ledger_gains_the_stat_columns(tmp_path):
    path = tmp_path / "ledger.sqlite"
    with Ledger(path) as led:
        led.enqueue("r", [("a", "export", 0, 3, {})], max_attempts=1)
        c = led.claim(_worker(), ["a"])
        led.finish(c, _worker(), "done", "ran", 0.0, "i", "c",
                   outputs=(OutputRecord("mesh.ply", 5, "cd" * 32, 123, 7),))
    db = sqlite3.connect(path)  # back to schema 3: the stat columns gone, the version 3
    db.executescript("CREATE TABLE o3 AS SELECT seq_id, stage, path, size, sha256 FROM outputs;"
                     "DROP TABLE outputs; ALTER TABLE o3 RENAME TO outputs;"
                     "UPDATE meta SET value='3' WHERE key='schema_version';")
    db.close()
    with Ledger(path) as led:
        assert led.outputs("a", "export") == (OutputRecord("mesh.ply", 5, "cd" * 32),)
        assert [e["detail"] for e in led.events("migrated")] == [f"schema 3 -> {SCHEMA_VERSION}"]
        led.enqueue("r2", [("a", "export", 0, 3, {})], max_attempts=1, force=True)
        c = led.claim(_worker(), ["a"])
        led.finish(c, _worker(), "done", "ran", 0.0, "i", "c",
                   outputs=(OutputRecord("mesh.ply", 5, "cd" * 32, 9, 8),))
        assert led.outputs("a", "export")[0].mtime_ns == 9
