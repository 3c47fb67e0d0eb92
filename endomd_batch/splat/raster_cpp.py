"""The fused CPU rasterizer: binning, blending forward and backward in one C++ extension.

`csrc/rasterize_cpu.cpp`, compiled on the user's machine with torch's extension mechanism
(`torch.utils.cpp_extension.load`, ninja + the system C++ compiler; `scripts/setup.sh` builds it
once into `<venv>/torch_extensions`, or `$ENDOMD_KERNEL_DIR`). Same semantics as the PyTorch
reference (`raster_torch.py`, which it is tested against); the projection stays PyTorch autograd.
If the extension cannot be built or loaded, `load_kernel()` says so once (a logging warning) and
returns None, and `render.backend: auto` uses the PyTorch backend.

Deterministic: a tile is processed whole by one thread and per-Gaussian gradients are summed in
a fixed order (no float atomics), so one build gives bit-identical results for any thread count
(builds with other flags, e.g. AVX2 against ENDOMD_KERNEL_PORTABLE, differ by rounding).

At run time the module set-up built is imported directly when its tag (source, flags, torch)
is current; only a missing or stale build goes through torch's build step.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import logging
import os
import shutil
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import torch

from endomd_batch.atomic import write_text_atomic
from endomd_batch.splat.camera import Camera
from endomd_batch.splat.project import Projected
from endomd_batch.splat.settings import RenderSettings

log = logging.getLogger(__name__)

_CSRC = Path(__file__).with_name("csrc")
SOURCES = (_CSRC / "rasterize_cpu.cpp", _CSRC / "project_cpu.cpp")  # compiled
HEADERS = (_CSRC / "project_cpu.h",)
EXT_NAME = "endomd_raster_cpu"


def cflags() -> list[str]:
    """-O3; -fno-trapping-math lets the compiler vectorise the branch-free per-pixel loops (no
    result changes: nothing reads floating-point exception flags); AVX2+FMA when the building
    CPU has them (the build is per machine; ENDOMD_KERNEL_PORTABLE=1 builds baseline x86-64 for
    a .venv shared by machines of different CPU generations)."""
    flags = ["-O3", "-fno-trapping-math"]
    if os.environ.get("ENDOMD_KERNEL_PORTABLE") == "1":
        return flags
    try:
        cpu = Path("/proc/cpuinfo").read_text().split("\n")
    except OSError:
        return flags
    have = set(next((ln.split(":", 1)[1].split() for ln in cpu if ln.startswith("flags")), []))
    if {"avx2", "fma"} <= have:
        flags += ["-mavx2", "-mfma"]
    return flags



def kernel_dir() -> Path:
    """Where the extension is built: $ENDOMD_KERNEL_DIR, else <sys.prefix>/torch_extensions
    (the venv), else torch's default cache when that is not writable."""
    env = os.environ.get("ENDOMD_KERNEL_DIR")
    if env:
        return Path(env)
    d = Path(sys.prefix) / "torch_extensions"
    if os.access(d if d.exists() else d.parent, os.W_OK):
        return d
    return Path(os.environ.get("TORCH_EXTENSIONS_DIR",
                               Path(tempfile.gettempdir()) / "torch_extensions"))


def build_kernel(verbose: bool = False):
    """Compile (if needed) and import the extension; raises on failure."""
    from torch.utils import cpp_extension

    d = kernel_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = os.environ.get("PATH", "")
    bindir = str(Path(sys.executable).parent)
    # ninja from PyPI lives next to the interpreter, which need not be on PATH (.venv/bin/python)
    if shutil.which("ninja") is None and shutil.which("ninja", path=bindir):
        os.environ["PATH"] = bindir + os.pathsep + path
    try:
        mod = cpp_extension.load(name=EXT_NAME, sources=[str(p) for p in SOURCES],
                                 extra_cflags=cflags(),
                                 build_directory=str(d), verbose=verbose)
    finally:
        if os.environ.get("PATH", "") != path:
            os.environ["PATH"] = path
    write_text_atomic(d / TAG_NAME, source_tag())
    return mod


TAG_NAME = "endomd_source.sha256"  # beside the built module: what it was built from


def source_tag() -> str:
    """What a build depends on: the C++ sources, the compiler flags and the torch version."""
    h = hashlib.sha256()
    for path in SOURCES + HEADERS:
        h.update(path.read_bytes())
    h.update(" ".join(cflags()).encode())
    h.update(torch.__version__.encode())
    return h.hexdigest()


def _import_built(d: Path):
    """The module built by `build_kernel` into `d`, imported directly when it was built from
    today's source, flags and torch; else None. This keeps torch's build step — ninja, and a
    lock file that a worker killed inside it would leave behind for every later run to wait
    on — off the run-time path: only set-up, or a stale build, compiles."""
    so, tag = d / f"{EXT_NAME}.so", d / TAG_NAME
    if not (so.is_file() and tag.is_file()) or tag.read_text().strip() != source_tag():
        return None
    spec = importlib.util.spec_from_file_location(EXT_NAME, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_LOAD_LOCK = threading.Lock()  # one build at a time when threads render concurrently


@functools.cache
def _load_kernel_once():
    try:
        return _import_built(kernel_dir()) or build_kernel()
    except Exception as exc:  # any build/load failure falls back to the reference backend
        msg = " ".join(str(exc).split())[-300:] or type(exc).__name__
        log.warning("render: the fused CPU rasterizer could not be built or loaded (%s); "
                    "using the PyTorch backend (run scripts/setup.sh to build it)", msg)
        return None


def load_kernel():
    """The extension module, or None (said once) when it cannot be built or loaded here."""
    with _LOAD_LOCK:
        return _load_kernel_once()


def kernel_available() -> bool:
    return load_kernel() is not None


@dataclass
class FusedLayout:
    """Per-tile Gaussian lists (depth order) and, per Gaussian, its pairs (gradient order)."""

    tile_size: int
    tile_offsets: torch.Tensor  # (n_tiles + 1,)
    pair_gauss: torch.Tensor  # (n_pairs,) index into the Projected arrays
    gauss_offsets: torch.Tensor  # (M + 1,)
    gauss_pairs: torch.Tensor  # (n_pairs,)

    @property
    def n_pairs(self) -> int:
        return int(self.pair_gauss.numel())


def _bin(ext, proj: Projected, camera: Camera, ts: int) -> FusedLayout:
    to, pg, go, gp = ext.bin_tiles(proj.means2d.detach(), proj.conics.detach(), proj.level,
                                   proj.extent_px, proj.depths.detach(), camera.width,
                                   camera.height, ts)
    return FusedLayout(ts, to, pg, go, gp)


def _blend_forward(ext, tensors, layout: FusedLayout, camera: Camera, consts) -> torch.Tensor:
    return ext.forward(*tensors, layout.tile_offsets, layout.pair_gauss, camera.width,
                       camera.height, layout.tile_size, *consts)


def _blend_backward(ext, grad_out, tensors, layout: FusedLayout, camera: Camera, consts):
    return ext.backward(grad_out, *tensors, layout.tile_offsets, layout.pair_gauss,
                        layout.gauss_offsets, layout.gauss_pairs, camera.width, camera.height,
                        layout.tile_size, *consts)


class _FusedComposite(torch.autograd.Function):
    """(means2d, conics, log-opacities, colours, depths) -> (H, W, 5) [rgb, z, 1]-weighted sums."""

    @staticmethod
    def forward(ctx, means2d, conics, logo, colors, depths, level, extent, ext, layout, camera,
                consts):
        tensors = (means2d.detach(), conics.detach(), logo.detach(), colors.detach(),
                   depths.detach(), level, extent)
        ctx.save_for_backward(*tensors)
        ctx.ext, ctx.layout, ctx.camera, ctx.consts = ext, layout, camera, consts
        return _blend_forward(ext, tensors, layout, camera, consts)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        g = _blend_backward(ctx.ext, grad_out.contiguous(), ctx.saved_tensors, ctx.layout,
                            ctx.camera, ctx.consts)
        return (*g, None, None, None, None, None, None)


def rasterize_cpp(proj: Projected, camera: Camera, settings: RenderSettings, ext=None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rasterize projected Gaussians with the fused kernel: rgb (H,W,3), depth_sum (H,W),
    alpha (H,W); the same contract as raster_torch.rasterize_torch."""
    ext = ext if ext is not None else load_kernel()
    if ext is None:
        raise RuntimeError("the fused CPU rasterizer is not available")
    H, W = camera.height, camera.width
    if proj.depths.shape[0] == 0:
        zero = (proj.means2d.sum() + proj.colors.sum() + proj.depths.sum()) * 0.0
        img = proj.means2d.new_zeros(H, W, 5) + zero
        return img[..., :3], img[..., 3], img[..., 4]
    layout = _bin(ext, proj, camera, settings.tile_size_px)
    consts = (float(settings.alpha_max), float(settings.transmittance_min))
    img = _FusedComposite.apply(proj.means2d, proj.conics, proj.log_opacities, proj.colors,
                                proj.depths, proj.level.detach(), proj.extent_px.detach(), ext,
                                layout, camera, consts)
    return img[..., :3], img[..., 3], img[..., 4]
