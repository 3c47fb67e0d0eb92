"""`generate_sequence`: one synthetic degraded colonoscopy sequence, written like real C3VDv2 data.

Pipeline: flush schedule → camera step lengths → colon mesh and texture → trajectory (`scene`) →
per frame: render (clean) → lens drops/debris → ball-lens drops, films (`lens_artefacts`) →
flush wash-out → encode. Every random choice comes from one `numpy.random.default_rng(spec.seed)`
split into independent child streams per component (`scene.streams`), so switching a degradation
off leaves the colon, the camera path and the other degradations unchanged, and the same spec
always gives byte-identical files.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from endomd_batch.coverage.obj_io import write_coverage_obj
from endomd_batch.data.omni import C3VDV2_INTRINSICS, OmniIntrinsics, format_intrinsics
from endomd_batch.data.synth import writer
from endomd_batch.data.synth.colon import ColonMesh
from endomd_batch.data.synth.degrade import apply_flush, apply_lens, flush_envelope
from endomd_batch.data.synth.lens_artefacts import apply_more_lens
from endomd_batch.data.synth.lens_depth import depth_noise
from endomd_batch.data.synth.render import Renderer
from endomd_batch.data.synth.scene import Scene, build_scene, streams
from endomd_batch.data.synth.spec import SynthSpec
from endomd_batch.data.synth.texture import MucosaTexture
from endomd_batch.errors import InputError
from endomd_batch.outputs_contract import GT_CLEAR_COVERAGE_NAME, SOURCE_COVERAGE_NAME

FPS = 29.97  # C3VD's frame rate, for the summary sheet's speed in mm/s
MESH_COLOUR_FOOTPRINT_MM = 0.3
NEW_KINDS = ("refract", "film")
# the coverage ground truth: C3VDv2's own definition (any primary ray of any frame) in the
# sequence folder, and the one a recording can be held to (frames outside flushes, pixels not
# hidden by a drop or debris; a thin film veils the wall but does not hide it) beside the truth


@dataclass(frozen=True)
class SynthResult:
    """What `generate_sequence` wrote and the sequence's key statistics."""

    name: str
    sequence_dir: Path  # OUT_ROOT/<name>
    groundtruth_dir: Path  # OUT_ROOT/groundtruth/<name>
    frames: int
    width: int
    height: int
    flush_intervals: tuple[tuple[int, int], ...]  # [start, stop) frame ranges
    speed_median_mm: float  # camera centre mm/frame
    speed_max_mm: float
    path_length_mm: float
    seconds: float  # wall time of the whole call

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


def camera_for(spec: SynthSpec) -> OmniIntrinsics:
    """The C3VDv2 omni camera scaled to the spec's size (InputError unless 1350:1080)."""
    w, h = spec.width, spec.height
    if abs(w / h - 1350 / 1080) > 2e-3 * 1.25:
        near = round(w * 1080 / 1350)
        raise InputError(
            f"synthetic sequences use the C3VDv2 camera (1350×1080, aspect 1.25): {w}×{h} does "
            f"not keep that aspect; try {w}×{near}"
        )
    return C3VDV2_INTRINSICS.scaled(w, h)


def _to_u8(image: np.ndarray) -> np.ndarray:
    return np.clip(image * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)


def generate_sequence(out_root: Path, spec: SynthSpec, workers: int = 2) -> SynthResult:
    """Write sequence `spec.name` into dataset root `out_root` (C3VDv2 layout + ground truth).

    Replaces an earlier synthetic sequence of the same name (never a real one); the root's
    camera_intrinsics.txt must match (InputError otherwise). `workers` threads render and encode frames concurrently.
    """
    t0 = time.perf_counter()
    out_root = Path(out_root)
    intr = camera_for(spec)
    intr_text = format_intrinsics(intr)
    if out_root.exists() and not out_root.is_dir():
        raise InputError("output root is not a folder", out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    writer.check_intrinsics(out_root, intr_text)
    writer.check_replaceable(out_root, spec.name)

    scene = build_scene(spec)
    frames = _FrameMaker.of(spec, scene, Renderer(scene.colon, scene.texture, intr, spec.specular))
    with writer.staging(out_root, spec.name) as (seq_dir, gt_dir):
        writer.make_frame_dirs(seq_dir, gt_dir)
        gt_files = [
            (seq_dir / "pose.txt", "".join(writer.pose_line(p) + "\n" for p in scene.poses)),
            (gt_dir / "spec.yaml", spec.to_yaml()),
        ]
        for path, text in gt_files:
            path.write_text(text, encoding="utf-8")
        with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
            # the mesh is independent of the frames: write it while they render
            mesh_job = pool.submit(_write_mesh, gt_dir / "mesh.ply", scene.colon, scene.texture)
            write = lambda i: frames.write(i, seq_dir, gt_dir)  # noqa: E731
            written = (pool.map(write, range(spec.frames)) if workers > 1
                       else (write(i) for i in range(spec.frames)))
            labels, seen, seen_clear = _fold_in(written, len(scene.colon.triangles))
            mesh_job.result()
        # the colon mesh as ray-cast, each face flagged observed, in C3VDv2's convention
        for path, observed in ((seq_dir / SOURCE_COVERAGE_NAME, seen),
                               (gt_dir / GT_CLEAR_COVERAGE_NAME, seen_clear)):
            write_coverage_obj(path, scene.colon.vertices, scene.colon.triangles, observed)
        lines = ["frame,flush,drop_fraction,debris_fraction"
                 + (",film_fraction" if spec.film_count else "")]
        lines += [f"{i},{f},{d:.6f},{b:.6f}" + (f",{m:.6f}" if spec.film_count else "")
                  for i, (f, d, b, m) in enumerate(labels)]
        (gt_dir / "labels.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")

        speeds = np.linalg.norm(np.diff(scene.poses[:, :3, 3], axis=0), axis=-1)
        med = float(np.median(speeds)) if len(speeds) else 0.0
        row = _summary_row(spec, med)
        seq_final, gt_final = writer.publish(out_root, spec.name, seq_dir, gt_dir, intr_text, row)

    return SynthResult(
        name=spec.name, sequence_dir=seq_final, groundtruth_dir=gt_final, frames=spec.frames,
        width=spec.width, height=spec.height, flush_intervals=tuple(scene.flushes),
        speed_median_mm=med, speed_max_mm=float(speeds.max()) if len(speeds) else 0.0,
        path_length_mm=float(speeds.sum()), seconds=time.perf_counter() - t0,
    )


@dataclass(frozen=True)
class _Frame:
    """One frame's images: the clean render and what the degraded camera recorded."""

    clean: np.ndarray  # (H, W, 3) uint8, noisy but not degraded
    rgb: np.ndarray  # (H, W, 3) uint8 as recorded (`clean` itself when nothing degrades it)
    depth_mm: np.ndarray  # (H, W) float64, corrupted under the lens where the spec says so
    drop: np.ndarray | None  # (H, W) bool lens masks, None while no blob is alive
    debris: np.ndarray | None
    film: np.ndarray | None = None  # None also while no film is on
    triangles: np.ndarray | None = None  # (H, W) colon triangle of each pixel's ray, -1: none
    flush: bool = False


@dataclass(frozen=True)
class _Written:
    """What writing frame i leaves for the sequence's own files."""

    labels: tuple[int, float, float, float]  # flush; drop, debris and film share of the view
    seen: np.ndarray  # colon triangles any pixel's primary ray hit
    seen_clear: np.ndarray  # … outside a flush, through no drop or debris


@dataclass(frozen=True)
class _FrameMaker:
    """Renders, degrades and writes frame i; what every frame shares is built once (`of`), and
    each frame draws from its own child generators, so threads may run frames in any order."""

    spec: SynthSpec
    scene: Scene
    renderer: Renderer
    envelope: np.ndarray  # (frames,) flush strength
    noise_rngs: list[np.random.Generator]
    flush_rngs: list[np.random.Generator]
    depth_rngs: list[np.random.Generator] | None  # depth-noise fields, only where a mode needs one
    occlusion_png: bytes  # the (empty) occlusion mask, the same for every frame
    n_view: float  # pixels inside the scope's view (the labels' denominator)

    @classmethod
    def of(cls, spec: SynthSpec, scene: Scene, renderer: Renderer) -> _FrameMaker:
        # the last two of build_scene's nine child streams: sensor noise and flush effects
        base, later = streams(spec.seed)
        r_noise, r_fx = base[7:9]
        noisy = spec.depth_corruption and spec.depth_corruption_mode in ("noise", "mixed")
        return cls(spec, scene, renderer, flush_envelope(scene.flushes, spec.frames),
                   r_noise.spawn(spec.frames), r_fx.spawn(spec.frames),
                   later[6].spawn(spec.frames) if noisy else None,
                   writer.png_bytes(np.zeros((spec.height, spec.width), np.uint8)),
                   float(renderer.view.sum()))

    def make(self, i: int) -> _Frame:
        # the ray caster holds the GIL but runs on all cores itself
        rendered = self.renderer.render(self.scene.poses[i])
        view = self.renderer.view
        img = rendered.image
        sigma = self.spec.noise_sigma / 255.0
        if sigma > 0:  # uniform noise of std σ (the shape does not matter, its cost does)
            noise = self.noise_rngs[i].random(img.shape, dtype=np.float32)
            noise -= 0.5
            img += noise * (sigma * np.sqrt(12.0, dtype=np.float32))
        img[~view] = 0.0
        clean = _to_u8(img)
        depth = rendered.depth_mm
        alive = [b for b in self.scene.blobs if b.active(i)]
        tris = rendered.triangles
        if not (alive or self.envelope[i] > 0):
            return _Frame(clean, clean, depth, None, None, triangles=tris)
        deg = clean.astype(np.float32) * (1.0 / 255.0)
        drop = debris = film = None
        if alive:
            dnoise = None
            if self.depth_rngs is not None:
                dnoise = depth_noise(self.depth_rngs[i], *view.shape)
            lens = apply_lens(deg, depth, alive, i, view, self.spec.depth_corruption, dnoise)
            deg, depth = lens.image, lens.depth_mm
            drop, debris = lens.drop_mask, lens.debris_mask
            more = [b for b in alive if b.kind in NEW_KINDS]
            if more:
                res = apply_more_lens(deg, depth, more, i, view, self.spec, dnoise)
                deg, depth, film = res.image, res.depth_mm, res.film_mask
                drop = drop | res.drop_mask
            depth[~view] = 0.0
        if self.envelope[i] > 0:
            deg = apply_flush(deg, float(self.envelope[i]), self.flush_rngs[i])
        deg[~view] = 0.0
        return _Frame(clean, _to_u8(deg), depth, drop, debris, film, tris,
                      bool(self.envelope[i] > 0))

    def write(self, i: int, seq_dir: Path, gt_dir: Path) -> _Written:
        """Write frame i's files; returns its labels and the triangles it saw."""
        f = self.make(i)
        mask = np.zeros((self.spec.height, self.spec.width), np.uint8)
        if f.drop is not None:
            mask[f.drop | f.debris] = 255
        if f.film is not None:
            mask[f.film] = 255
        paths = writer.frame_paths(seq_dir, gt_dir, i)
        clean_png = writer.png_bytes(f.clean)
        paths["rgb"].write_bytes(clean_png if f.rgb is f.clean else writer.png_bytes(f.rgb))
        paths["depth"].write_bytes(writer.depth_tiff_bytes(writer.encode_depth(f.depth_mm)))
        paths["occlusion"].write_bytes(self.occlusion_png)
        paths["transient"].write_bytes(writer.png_bytes(mask))
        paths["clean"].write_bytes(clean_png)
        fd = float(f.drop.sum()) / self.n_view if f.drop is not None else 0.0
        fb = float(f.debris.sum()) / self.n_view if f.debris is not None else 0.0
        fm = float(f.film.sum()) / self.n_view if f.film is not None else 0.0
        tri = f.triangles
        seen = np.unique(tri[tri >= 0])
        if f.flush:
            clear = np.zeros(0, np.int64)
        else:
            hidden = f.drop | f.debris if f.drop is not None else np.zeros(tri.shape, bool)
            clear = np.unique(tri[(tri >= 0) & ~hidden])
        return _Written((int(self.envelope[i] > 0), fd, fb, fm), seen, clear)


def _fold_in(written, n_faces: int) -> tuple[list, np.ndarray, np.ndarray]:
    """(labels per frame, faces seen, faces seen clear) of the frames' `_Written`s, folded in as
    they arrive, so no frame's face list is kept."""
    seen, seen_clear = np.zeros(n_faces, bool), np.zeros(n_faces, bool)
    labels = []
    for w in written:
        seen[w.seen] = True
        seen_clear[w.seen_clear] = True
        labels.append(w.labels)
    return labels, seen, seen_clear


def _write_mesh(path: Path, colon: ColonMesh, texture: MucosaTexture) -> None:
    """The colon in the pose world frame (mm), vertex colours from the albedo (display gamma)."""
    tc = colon.texcoords
    cols = 512
    rows = -(-len(tc) // cols)
    pad = rows * cols - len(tc)

    def grid(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, np.zeros(pad)]).reshape(rows, cols).astype(np.float32)

    alb = texture.albedo(grid(tc[:, 0]), grid(tc[:, 1]),
                         np.full((rows, cols), MESH_COLOUR_FOOTPRINT_MM, np.float32))
    rgb = alb.reshape(3, -1)[:, : len(tc)].T.astype(np.float64) ** (1.0 / 2.2)
    ok = o3d.io.write_triangle_mesh(str(path), colon.export_mesh(rgb), write_ascii=False,
                                    compressed=False, write_triangle_uvs=False)
    if not ok:
        raise InputError("cannot write the colon mesh", path)


def _summary_row(spec: SynthSpec, speed_median_mm: float) -> dict[str, str]:
    """A summary-sheet row. Debris/Deformation describe the colon (clean, rigid: "no"); lens
    contamination and flushes are Tags, as in the real sheet. Camera Speed: median mm/s."""
    flush = f"; {spec.flush_count} water-flush intervals of {spec.flush_frames} frames"
    return {
        "Colon": "synth",
        "Segment": "synthetic",
        "Phantom Number": "t0",
        "Video Number ": "v1",
        "Video Name": spec.name,
        "Camera Speed": f"{speed_median_mm * FPS:.1f}",
        "Edge Enhancement": "",
        "Brightness": "",
        "Debris": "no",
        "Deformation": "no",
        "Open End Visible": "no",
        "Tags": "; ".join(spec.tags),
        "Comments": f"synthetic (endomd-batch synth, seed {spec.seed})"
                    + (flush if spec.flush_count else ""),
        "Qualitative Score": "",
        "Quantitative Score": "",
        "Youtube Preview URL ID": "",
        "Total Frames": str(spec.frames),
    }
