"""The seven stages of one sequence as jobs: ingest → match → slam → refine → export → coverage →
evaluate.

A job is a JSON-able `JobSpec` (what the ledger stores and Ray ships); `execute` runs it in
whatever process holds it and returns a `JobResult` — it never touches the ledger, and writes only
inside the sequence's own output folder. Each stage first hashes its inputs and its part of the
config; when both equal those of its last success (recorded in the ledger) and every file it
recorded then is still there with the same size and sha256 (`job.records`), it is skipped as
`unchanged`; an output missing or different makes it run again (`repair` says which), the SLAM
resuming from its newest checkpoint. What a job wrote comes back in its result for the ledger.

The "match" stage precomputes what the SLAM will ask the matcher for whatever its state: the
global descriptor of every frame (every keyframe and relocalization query uses one), into the
same HDF5 MatchCache the SLAM reads. Pairs are left to the SLAM: it matches a frame against its
current keyframe, known only during the run; precomputing consecutive pairs was measured to hit
5 of the 39 pairs a 40-frame demo sequence needed, at ~1.8 MB of cache per pair at 675×540.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from endomd_batch.errors import EndoMDError, one_line
from endomd_batch.fingerprints import hash_files, hash_json, hash_tree_stat
from endomd_batch.job.records import record, verify
from endomd_batch.job.skip import StageDone, repair_note, skip_test, store_hash_of
from endomd_batch.job.spec import JobResult, JobSpec, Progress, Recorded
from endomd_batch.outputs_contract import (
    COVERAGE_GT_NAME,
    MASK_DIR,
    ONLINE_DIR,
    RENDERS_NAME,
    SLAM_REQUIRED,
    SequenceOutputs,
    refine_enabled,
)
from endomd_batch.stage_config import stage_config_hash


def _config(spec: JobSpec, device: str | None = None):
    from endomd_batch.config import EndoMDConfig

    cfg = EndoMDConfig.model_validate(spec.config)
    if device is not None:
        cfg.device = device
    return cfg


def drop_damaged_cache(path: Path) -> bool:
    """Read every dataset of a matcher cache; delete the file if any read fails. A worker killed
    while the SLAM or the match stage wrote into it can leave a file that opens but is damaged;
    the cache holds only derivable data, so dropping it costs only recomputation (the matcher is
    deterministic: same results). Returns whether it was dropped."""
    import h5py

    if not path.exists():
        return False
    try:
        with h5py.File(path, "r") as f:
            f.visititems(lambda _n, obj: obj[()] if isinstance(obj, h5py.Dataset) else None)
        return False
    except Exception:  # h5py raises OSError, KeyError, RuntimeError… on damaged files
        path.unlink(missing_ok=True)
        return True


def _cache_path(cfg, store_path: Path) -> Path:
    from endomd_batch.matching.base import matcher_key
    from endomd_batch.matching.cache import cache_path_for
    from endomd_batch.matching.registry import build_matcher

    return cache_path_for(store_path, matcher_key(build_matcher(cfg.matching)))


def _run_ingest(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    from endomd_batch.data.coverage_gt import keep_coverage_mesh
    from endomd_batch.data.framestore import FrameStore
    from endomd_batch.data.ingest import FrameRange, ingest_sequence

    cfg = _config(spec)
    frames = None if spec.frames is None else FrameRange(**spec.frames)
    out = Path(spec.out_dir)
    # ingest decides "current" from the sources; a store that is not what this job recorded
    # (truncated, replaced) is rebuilt whatever they say
    # (the kept coverage mesh is refreshed from the source below: no reason to rebuild the store)
    damage = [] if spec.force else [d for d in verify(out, recorded.outputs)
                                    if d.path != COVERAGE_GT_NAME]
    res = ingest_sequence(Path(spec.seq_dir), SequenceOutputs(out).frame_store, cfg.ingest,
                          frames=frames,
                          sequence_id=spec.seq_id, force=spec.force or bool(damage),
                          progress=progress)
    keep_coverage_mesh(Path(spec.seq_dir), SequenceOutputs(out).coverage_gt)
    with FrameStore(res.store_path) as store:
        fingerprint = store.attrs.get("input_fingerprint")
    ch = stage_config_hash("ingest", spec.config, spec.frames)
    return StageDone("unchanged" if res.skipped else "ran", fingerprint, ch, res.n_frames,
                     repair=repair_note(damage))


def _run_match(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    from endomd_batch.data.framestore import FrameStore
    from endomd_batch.matching.base import MatchImage, matcher_key
    from endomd_batch.matching.cache import CachedMatcher, cache_path_for
    from endomd_batch.matching.registry import build_matcher

    cfg = _config(spec, device)
    store_path = SequenceOutputs(spec.out_dir).frame_store
    ih = store_hash_of(store_path)
    matcher = build_matcher(cfg.matching)
    ch = stage_config_hash("match", spec.config)  # the matcher's key: it names the cache too
    cache = cache_path_for(store_path, matcher_key(matcher))
    if skip_test(recorded, ih, ch, Path(spec.out_dir), [cache], spec.force)[0] \
            and not drop_damaged_cache(cache):
        return StageDone("unchanged", ih, ch)
    drop_damaged_cache(cache)
    with FrameStore(store_path) as store:
        cached = CachedMatcher.open(matcher, store_path, ih)
        try:
            for f in store:
                cached.descriptor(MatchImage(f.position, f.rgb))
                if progress is not None:
                    progress(f.position + 1, len(store))
        finally:
            cached.close()
        n = len(store)
    return StageDone("ran", ih, ch, n, f"{cached.computed_descriptors} descriptors computed")


def _run_slam(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    from endomd_batch.job.slam_stage import run_slam_stage

    outs = SequenceOutputs(spec.out_dir)
    refine = refine_enabled(spec.config)
    if not refine:  # the outputs of an earlier run with the hindsight pass are no longer ours
        shutil.rmtree(outs.online.root, ignore_errors=True)
        shutil.rmtree(outs.refine_work, ignore_errors=True)
        outs.refine_run.unlink(missing_ok=True)
    slam_dir = outs.online if refine else outs
    ih = store_hash_of(outs.frame_store)
    ch = stage_config_hash("slam", spec.config)
    required = [slam_dir.root / name for name in SLAM_REQUIRED]
    unchanged, damage = skip_test(recorded, ih, ch, outs.root, required, spec.force)
    if unchanged:
        return StageDone("unchanged", ih, ch)
    cfg = _config(spec, device)
    drop_damaged_cache(_cache_path(cfg, outs.frame_store))
    # a rerun after an interruption, or of a finished run whose outputs were damaged, continues
    # from the newest checkpoint; --force/--restart starts afresh
    prefix = f"{ONLINE_DIR}/" if refine else ""
    transient_damaged = any(d.path == f"{prefix}{RENDERS_NAME}"
                            or d.path.startswith(f"{prefix}{MASK_DIR}/") for d in damage)
    res = run_slam_stage(outs.frame_store, slam_dir.root, cfg, resume=not spec.force,
                         progress=None if progress is None else (lambda d, n, _log: progress(d, n)),
                         transient_intact=not transient_damaged)
    resumed = "" if res.resumed_from is None else f"resumed after frame {res.resumed_from}; "
    skipped = "".join(f"; {n}" for n in res.notes)  # checkpoints that could not be used
    return StageDone("ran", ih, ch, res.n_frames,
                     f"{resumed}{res.n_keyframes} keyframes, {res.n_static} Gaussians, "
                     f"{res.matcher_pairs_computed} pairs matched in the SLAM{skipped}",
                     repair_note(damage))


def _run_refine(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    """The hindsight pass; when it fails the online outputs are exported in its place (copied
    to the usual names) and the failure is noted, so the job's later stages still run and
    nothing is lost. A failed pass is retried by the next run (its config hash is not kept)."""
    from endomd_batch.job.refine_stage import online_inputs, publish_online, run_refine_stage

    if not refine_enabled(spec.config):
        return StageDone("ran", None, None, note="refine disabled (refine.enabled: false)")
    outs = SequenceOutputs(spec.out_dir)
    ih = hash_json([store_hash_of(outs.frame_store), hash_files(online_inputs(outs.online)),
                    hash_tree_stat(outs.online.masks)])
    ch = stage_config_hash("refine", spec.config)
    required = [outs.root / name for name in SLAM_REQUIRED]
    unchanged, damage = skip_test(recorded, ih, ch, outs.root, required, spec.force)
    if unchanged:
        return StageDone("unchanged", ih, ch)
    cfg = _config(spec, device)
    try:
        res = run_refine_stage(outs.frame_store, outs.root, cfg, resume=not spec.force,
                               progress=None if progress is None else
                               (lambda _phase, d, n: progress(d, n)))
    except Exception as exc:
        reason = describe_error(exc, spec.out_dir)
        publish_online(outs, reason)
        return StageDone("fallback", ih, None, note=f"refine failed ({reason}); the online "
                         "outputs are exported instead", repair=repair_note(damage))
    st = res.stats
    resumed = "" if res.resumed_from is None else f"resumed at step {res.resumed_from}; "
    return StageDone("ran", ih, ch, res.n_frames,
                     f"{resumed}{st['pruned_unsupported']} unsupported Gaussians pruned, "
                     f"{st['poses_refined']} poses refined, {res.n_static} Gaussians",
                     repair_note(damage))


def _run_export(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    from endomd_batch.export.mesh import export_mesh

    outs = SequenceOutputs(spec.out_dir)
    inputs = outs.slam_inputs_of_export
    if refine_enabled(spec.config):
        inputs = inputs + outs.online.slam_inputs_of_export
    ih = hash_json([store_hash_of(outs.frame_store), hash_files(inputs)])
    ch = stage_config_hash("export", spec.config)
    cfg = _config(spec)
    if not cfg.export.mesh:
        # a mesh of an earlier export with other settings is no output of this one: it would be
        # recorded as this job's, evaluated and shown in the report
        stale = outs.mesh.is_file()
        outs.mesh.unlink(missing_ok=True)
        return StageDone("ran", ih, ch, note="mesh export disabled (export.mesh: false)"
                         + ("; removed the mesh.ply of an earlier export" if stale else ""))
    unchanged, damage = skip_test(recorded, ih, ch, outs.root, [outs.mesh], spec.force)
    if unchanged:
        return StageDone("unchanged", ih, ch)
    res = export_mesh(outs.root, outs.frame_store, cfg.export, cfg.render, device)
    note = f"mesh: {res.n_views} views, {res.n_triangles} triangles"
    if refine_enabled(spec.config) and outs.online.is_sequence_output():
        online = export_mesh(outs.online.root, outs.frame_store, cfg.export, cfg.render, device)
        note += f"; online mesh: {online.n_triangles} triangles"
    return StageDone("ran", ih, ch, note=note, repair=repair_note(damage))


def _run_coverage(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    from endomd_batch.coverage.compute import compute_coverage

    outs = SequenceOutputs(spec.out_dir)
    files = [outs.coverage_json, outs.coverage_ply, outs.coverage_obj, outs.coverage_map]
    ih = hash_json([store_hash_of(outs.frame_store),
                    hash_files([outs.mesh, outs.trajectory, outs.frames_csv]),
                    hash_tree_stat(outs.masks)])
    ch = stage_config_hash("coverage", spec.config)
    cfg = _config(spec)
    if not (cfg.coverage.enabled and cfg.export.mesh):
        # outputs of an earlier run with other settings are no outputs of this one
        stale = [p for p in files if p.is_file()]
        for p in stale:
            p.unlink()
        why = ("disabled (coverage.enabled: false)" if not cfg.coverage.enabled
               else "no mesh.ply to ray-cast (export.mesh: false)")
        return StageDone("ran", ih, ch, note=f"coverage {why}"
                         + ("; removed the coverage files of an earlier run" if stale else ""))
    unchanged, damage = skip_test(recorded, ih, ch, outs.root, files, spec.force)
    if unchanged:
        return StageDone("unchanged", ih, ch)
    res = compute_coverage(outs.root, outs.frame_store, cfg.coverage)
    return StageDone("ran", ih, ch, note=f"coverage {res.fraction:.1%} of "
                     f"{res.explored_length_mm:.0f} mm explored, {res.n_holes} blind spots",
                     repair=repair_note(damage))


def _run_evaluate(spec: JobSpec, device: str, recorded, progress: Progress | None) -> StageDone:
    from endomd_batch.evaluate.sequence import evaluate_sequence

    outs = SequenceOutputs(spec.out_dir)
    gt = Path(spec.gt_dir) if spec.gt_dir else None
    inputs = outs.slam_inputs_of_export + [outs.trajectory_gt, outs.mesh, outs.coverage_json,
                                           outs.coverage_gt]
    trees = [hash_tree_stat(outs.masks), hash_tree_stat(gt)]
    online = refine_enabled(spec.config) and outs.online.is_sequence_output()
    if online:
        inputs += outs.online.slam_inputs_of_export + [outs.online.mesh]
        trees.append(hash_tree_stat(outs.online.masks))
    ih = hash_json([hash_files(inputs), *trees])
    ch = stage_config_hash("evaluate", spec.config)
    unchanged, damage = skip_test(recorded, ih, ch, outs.root, [outs.metrics], spec.force)
    if unchanged:
        return StageDone("unchanged", ih, ch)
    evaluate_sequence(outs.root, _config(spec), gt)
    if online:  # the same figures for the online result, beside it
        evaluate_sequence(outs.online.root, _config(spec), gt, store_path=outs.frame_store)
    return StageDone("ran", ih, ch, repair=repair_note(damage))


_RUNNERS = {"ingest": _run_ingest, "match": _run_match, "slam": _run_slam,
            "refine": _run_refine, "export": _run_export, "coverage": _run_coverage,
            "evaluate": _run_evaluate}


_DISK_FULL = ("No space left on device", "File too large", "Disk quota exceeded",
              "database or disk is full")


def describe_error(exc: BaseException, where: str | None = None) -> str:
    """One line a user can act on: project errors as they are, OS errors with their file; a full
    disk says so whichever library hit it (HDF5 reports it as a RuntimeError without the file)."""
    if isinstance(exc, EndoMDError):
        text = str(exc)
    elif isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    else:
        text = f"{type(exc).__name__}: {exc}"
    full = next((m for m in _DISK_FULL if m in text), None)
    if full is not None and not isinstance(exc, EndoMDError):
        text = f"{getattr(exc, 'filename', None) or where}: disk full while writing ({full})"
    return one_line(text)


def sweep_partial_files(out_dir: Path) -> list[Path]:
    """Remove the temporaries (`.<name>.*.part<ext>`, see atomic.py) a killed attempt left in a
    sequence folder. Safe at the start of a job: one job of a sequence runs at a time."""
    removed = []
    if out_dir.is_dir():
        for p in out_dir.rglob(".*.part*"):
            if p.is_file():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def execute(spec: JobSpec, device: str, recorded: dict | None = None,
            progress: Progress | None = None) -> JobResult:
    """Run one job; every failure comes back as a `failed` result with a one-line reason.
    `recorded`: the ledger's record of its last success (see `Recorded.of`)."""
    t0 = time.perf_counter()
    rec = Recorded.of(recorded)
    try:
        out = Path(spec.out_dir)
        sweep_partial_files(out)
        done = _RUNNERS[spec.stage](spec, device, rec, progress)
        # unchanged: the recorded files were just verified, no need to hash them twice; a ledger
        # from before output records gets them now
        outputs = rec.outputs if done.outcome == "unchanged" and rec.outputs else \
            record(spec.stage, out, refine_enabled(spec.config))
    except Exception as exc:  # the job fails alone; the worker lives on for the next one
        return JobResult(spec.seq_id, spec.stage, "failed", "error", time.perf_counter() - t0,
                         note=describe_error(exc, spec.out_dir))
    return JobResult(spec.seq_id, spec.stage, "done", done.outcome, time.perf_counter() - t0,
                     done.input_hash, done.config_hash, done.n_frames, done.note,
                     [o.to_dict() for o in outputs], done.repair)
