"""The output contract: every file a sequence folder (and a cohort's output root) holds, named
once (design.md §4). A leaf: it imports nothing of the package, so every layer can use it.

`SequenceOutputs(folder)` gives each file's path; `is_sequence_output` answers, for every
command (export, evaluate, report, summary), whether a folder holds a run's outputs. Which stage
writes which of these files (the ledger's records) is `STAGE_FILES`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# per sequence, written by ingest
FRAME_STORE_NAME = "frames.h5"
# … by the SLAM
TRAJECTORY_NAME = "trajectory.txt"
TRAJECTORY_GT_NAME = "trajectory_gt.txt"
FRAMES_CSV_NAME = "frames.csv"
STATIC_PLY_NAME = "static_gaussians.ply"
CONFIG_NAME = "config.yaml"
RUN_INFO_NAME = "slam_run.json"
MASK_DIR = "transient"  # transient/NNNN.exr, one α^t mask per processed frame
RENDERS_NAME = "transient_renders.h5"
PARTS_DIR = "transient_parts"  # transient rows committed at each checkpoint, merged at the end
CHECKPOINT_DIR = "checkpoints"
# … by export, evaluate and report
# … by the hindsight pass (refine): with it on, the SLAM writes its outputs (the names above,
# but not the frame store) into ONLINE_DIR and refine writes the refined ones under the usual
# names beside the store; its scratch and checkpoints live in REFINE_WORK_DIR
ONLINE_DIR = "online"
REFINE_RUN_NAME = "refine_run.json"
REFINE_WORK_DIR = "refine_work"
MESH_NAME = "mesh.ply"
# … by the coverage stage (README "Coverage"); ingest keeps a C3VDv2 sequence's own coverage mesh
COVERAGE_PLY_NAME = "coverage.ply"
COVERAGE_OBJ_NAME = "coverage_mesh.obj"
COVERAGE_JSON_NAME = "coverage.json"
COVERAGE_MAP_NAME = "coverage_map.png"
COVERAGE_GT_NAME = "coverage_mesh_gt.obj"
# in a source sequence folder (C3VDv2 and the generator): the dataset's coverage mesh; beside a
# synthetic sequence's ground truth: the clear-lens one (generator: flush frames and pixels behind
# drops or debris observe nothing)
SOURCE_COVERAGE_NAME = "coverage_mesh.obj"
GT_CLEAR_COVERAGE_NAME = "coverage_clear_mesh.obj"
METRICS_NAME = "metrics.json"
PLOTS_DIR = "plots"

# per cohort, in the output root
LEDGER_NAME = "ledger.sqlite"
SUMMARY_NAME = "summary.csv"
REPORT_DIR = "report"

# The files each stage owns, as globs relative to the sequence folder: a damaged file names the
# stage that redoes it. Not `checkpoints/` nor the transient parts (resume state, replaced as the
# SLAM runs), nor the matcher cache (derivable, checked in full before each use), nor plots.
# The SLAM's outputs a finished run always has (the slam job is not skipped without them);
# ground truth, the run info and the transient field come on top.
SLAM_REQUIRED = (TRAJECTORY_NAME, FRAMES_CSV_NAME, STATIC_PLY_NAME, CONFIG_NAME)
STAGE_FILES: dict[str, tuple[str, ...]] = {
    "ingest": (FRAME_STORE_NAME, COVERAGE_GT_NAME),
    "match": (),
    "slam": (*SLAM_REQUIRED, TRAJECTORY_GT_NAME, RUN_INFO_NAME, RENDERS_NAME, f"{MASK_DIR}/*.exr"),
    "refine": (*SLAM_REQUIRED, TRAJECTORY_GT_NAME, RUN_INFO_NAME, RENDERS_NAME,
               f"{MASK_DIR}/*.exr", REFINE_RUN_NAME),
    "export": (MESH_NAME,),
    "coverage": (COVERAGE_PLY_NAME, COVERAGE_OBJ_NAME, COVERAGE_JSON_NAME, COVERAGE_MAP_NAME),
    "evaluate": (METRICS_NAME,),
}
# with refine on, the stages that also write the online result's copy in ONLINE_DIR
_ONLINE_TOO = ("export", "evaluate")


def stage_files(stage: str, refine: bool) -> tuple[str, ...]:
    """The globs of the files `stage` owns, for a run with the hindsight pass on or off: with
    it on the SLAM's go to ONLINE_DIR, and the online mesh and metrics sit there too; with it
    off refine owns nothing."""
    if not refine:
        return () if stage == "refine" else STAGE_FILES[stage]
    if stage == "slam":
        return tuple(f"{ONLINE_DIR}/{g}" for g in STAGE_FILES[stage])
    extra = tuple(f"{ONLINE_DIR}/{g}" for g in STAGE_FILES[stage]) if stage in _ONLINE_TOO else ()
    return STAGE_FILES[stage] + extra


def refine_enabled(config: dict | None) -> bool:
    """Whether a resolved config (model_dump, json mode) runs the hindsight pass."""
    return bool((config or {}).get("refine", {}).get("enabled", False))


@dataclass(frozen=True)
class SequenceOutputs:
    """The paths of one sequence folder's files."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def frame_store(self) -> Path:
        return self.root / FRAME_STORE_NAME

    @property
    def trajectory(self) -> Path:
        return self.root / TRAJECTORY_NAME

    @property
    def trajectory_gt(self) -> Path:
        return self.root / TRAJECTORY_GT_NAME

    @property
    def frames_csv(self) -> Path:
        return self.root / FRAMES_CSV_NAME

    @property
    def static_ply(self) -> Path:
        return self.root / STATIC_PLY_NAME

    @property
    def config(self) -> Path:
        return self.root / CONFIG_NAME

    @property
    def run_info(self) -> Path:
        return self.root / RUN_INFO_NAME

    @property
    def masks(self) -> Path:
        return self.root / MASK_DIR

    @property
    def transient_renders(self) -> Path:
        return self.root / RENDERS_NAME

    @property
    def transient_parts(self) -> Path:
        return self.root / PARTS_DIR

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINT_DIR

    @property
    def coverage_ply(self) -> Path:
        return self.root / COVERAGE_PLY_NAME

    @property
    def coverage_obj(self) -> Path:
        return self.root / COVERAGE_OBJ_NAME

    @property
    def coverage_json(self) -> Path:
        return self.root / COVERAGE_JSON_NAME

    @property
    def coverage_map(self) -> Path:
        return self.root / COVERAGE_MAP_NAME

    @property
    def coverage_gt(self) -> Path:
        """A C3VDv2 sequence's own coverage_mesh.obj, kept by ingest (ground truth)."""
        return self.root / COVERAGE_GT_NAME

    @property
    def sequence_id(self) -> str:
        """The sequence this folder holds outputs of (its online/ copy belongs to its parent)."""
        return self.root.parent.name if self.root.name == ONLINE_DIR else self.root.name

    @property
    def online(self) -> SequenceOutputs:
        """The online SLAM's outputs when the hindsight pass runs (ONLINE_DIR)."""
        return SequenceOutputs(self.root / ONLINE_DIR)

    @property
    def refine_run(self) -> Path:
        return self.root / REFINE_RUN_NAME

    @property
    def refine_work(self) -> Path:
        return self.root / REFINE_WORK_DIR

    @property
    def mesh(self) -> Path:
        return self.root / MESH_NAME

    @property
    def metrics(self) -> Path:
        return self.root / METRICS_NAME

    @property
    def plots(self) -> Path:
        return self.root / PLOTS_DIR

    @property
    def slam_inputs_of_export(self) -> list[Path]:
        """The SLAM outputs the mesh export (and so the evaluation) reads."""
        return [self.static_ply, self.trajectory, self.frames_csv]

    def is_sequence_output(self) -> bool:
        """Whether the SLAM wrote its outputs here (its trajectory: every later command reads
        it)."""
        return self.trajectory.is_file()

    def is_evaluated(self) -> bool:
        return self.metrics.is_file()


def sequence_output_dirs(path: Path) -> list[Path]:
    """`[path]` when it is a sequence output folder, else its sub-folders that are (sorted);
    empty when neither."""
    path = Path(path)
    if SequenceOutputs(path).is_sequence_output():
        return [path]
    if not path.is_dir():
        return []
    return sorted(p for p in path.iterdir() if p.is_dir() and SequenceOutputs(p).is_sequence_output())


def evaluated_dirs(output_root: Path) -> list[Path]:
    """The sequence folders of an output root that hold metrics, sorted by name."""
    return sorted(p.parent for p in Path(output_root).glob(f"*/{METRICS_NAME}"))
