#!/usr/bin/env python
"""Forward+backward time and peak memory of the Gaussian renderer.

Random colon-like scenes (Gaussians in front of the camera at 10-80 mm, sigma 0.2-1 mm,
opacities sigmoid(-1..2.5), a pinhole with ~80 deg horizontal field of view) with N = 2k, 10k,
50k Gaussians at 168x135 and 337x270: on the CPU the PyTorch reference and the fused C++ kernel
(backend cpp, when it builds), each cpp row with its time and peak memory relative to the torch
row before it; on a CUDA machine also both GPU backends and gsplat at 675x540 with 100k Gaussians.

Each configuration runs in a fresh subprocess so that its peak resident memory can be measured
(peak RSS minus RSS before the first render). Time = best and median of --reps runs after one
warm-up, wall clock, and the best CPU time of the process (all threads: on a machine shared with
other work it is the steadier figure); the loss is sum(rgb) + sum(depth) + sum(alpha), backward to every parameter and the pose.
On a shared machine the best of several runs is the figure to compare; with more torch threads
than free cores, OpenMP's spin-waiting can slow every run many-fold (use --threads 1 or
OMP_WAIT_POLICY=PASSIVE there).

    .venv/bin/python scripts/benchmark_render.py [--reps 5] [--device cpu|cuda|all]
        [--cases 10000x168x135,50000x337x270]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: no spin-waiting on shared cores

import argparse
import json
import resource
import subprocess
import sys
import time

CPU_CASES = [(n, w, h) for (w, h) in ((168, 135), (337, 270)) for n in (2_000, 10_000, 50_000)]
GPU_EXTRA = [(100_000, 675, 540)]
# forward+backward of a straightforward tiled PyTorch rasterizer, measured on the 2-core CPU
# the issue was filed on (issue 3), for comparison
BAR_S = {(10_000, 168, 135): 0.2, (50_000, 337, 270): 7.0}


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def run_one(n: int, width: int, height: int, device: str, backend: str, reps: int,
            isotropic: bool, threads: int) -> dict:
    import torch

    if threads:
        torch.set_num_threads(threads)
    from endomd_batch.splat import RenderSettings, render
    from endomd_batch.splat.testing import colon_camera, random_gaussians

    dev = torch.device(device)
    cam = colon_camera(width, height)
    g = random_gaussians(n, cam, isotropic=isotropic, device=dev,
                         generator=torch.Generator().manual_seed(0))
    params = [t for t in (g.means, g.log_scales, g.logit_opacities, g.colors, g.quats)
              if t is not None]
    for t in params:
        t.requires_grad_()
    pose = torch.eye(4, device=dev, requires_grad=True)
    settings = RenderSettings(backend=backend)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def step():
        r = render(g, cam, pose, settings)
        loss = r.rgb.sum() + r.depth.sum() + r.alpha.sum()
        torch.autograd.grad(loss, params + [pose])
        return r

    base_rss = _rss_bytes()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
        base_cuda = torch.cuda.memory_allocated(dev)
    r = step()  # warm-up
    sync()
    times, fwd, cpu = [], [], []
    for _ in range(reps):
        sync()
        t0 = time.perf_counter()
        with torch.no_grad():
            render(g, cam, pose, settings)
        sync()
        t1 = time.perf_counter()
        c1 = time.process_time()
        step()
        sync()
        t2 = time.perf_counter()
        cpu.append(time.process_time() - c1)
        fwd.append(t1 - t0)
        times.append(t2 - t1)
    times.sort()
    out = {
        "n": n, "width": width, "height": height, "device": device, "backend": backend,
        "best_s": times[0], "median_s": times[len(times) // 2], "fwd_nograd_s": min(fwd),
        "cpu_best_s": min(cpu),
        "alpha_mean": float(r.alpha.detach().mean()),
        "visible": int(r.static.visible.sum()),
        "threads": torch.get_num_threads(),
    }
    if dev.type == "cuda":
        out["peak_mb"] = (torch.cuda.max_memory_allocated(dev) - base_cuda) / 2**20
        out["device_name"] = torch.cuda.get_device_name(dev)
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        out["peak_mb"] = max(0, peak - base_rss) / 2**20
    return out


def _child(args) -> dict:
    cmd = [sys.executable, __file__, "--one", json.dumps(args)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        return {**args, "error": (res.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--device", choices=["cpu", "cuda", "all"], default="all")
    ap.add_argument("--anisotropic", action="store_true", help="3 scales + rotation per Gaussian")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("--cases", default=None,
                    help="comma list of NxWxH for the CPU/GPU cases (default: all six)")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        print(json.dumps(run_one(**json.loads(a.one))))
        return

    import torch

    from endomd_batch.splat.raster_cpp import load_kernel

    cases = CPU_CASES if not a.cases else [tuple(int(v) for v in c.split("x"))
                                           for c in a.cases.split(",")]
    runs = []
    if a.device in ("cpu", "all"):
        cpu_backends = ["torch"] + (["cpp"] if load_kernel() is not None else [])
        runs += [dict(n=n, width=w, height=h, device="cpu", backend=b)
                 for n, w, h in cases for b in cpu_backends]
    if a.device in ("cuda", "all") and torch.cuda.is_available():
        import importlib.util

        backends = ["torch"] + (["gsplat"] if importlib.util.find_spec("gsplat") else [])
        for b in backends:
            runs += [dict(n=n, width=w, height=h, device="cuda", backend=b) for n, w, h in cases]
        if "gsplat" in backends:
            runs += [dict(n=n, width=w, height=h, device="cuda", backend="gsplat")
                     for n, w, h in GPU_EXTRA]
    elif a.device == "cuda":
        print("no CUDA device: nothing to run")
        return

    iso = not a.anisotropic
    print(f"splat render benchmark: {'isotropic' if iso else 'anisotropic'} Gaussians, "
          f"reps={a.reps}, CPU threads={a.threads or torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}")
    header = ("| device | backend | N | image | fwd+bwd best (ms) | median (ms) | fwd no-grad (ms) "
              "| CPU time best (ms) | peak mem (MB) | mean alpha | issue bar (ms) | time vs torch "
              "| CPU time vs torch | peak vs torch |")
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    base = {}
    for run in runs:
        res = _child({**run, "reps": a.reps, "isotropic": iso, "threads": a.threads})
        if "error" in res:
            print(f"| {run['device']} | {run['backend']} | {run['n']} | {run['width']}x{run['height']} "
                  f"| error: {res['error']} |")
            continue
        bar = BAR_S.get((run["n"], run["width"], run["height"])) if run["device"] == "cpu" else None
        dev = res.get("device_name", "cpu")
        key = (run["device"], run["n"], run["width"], run["height"])
        rel_t = rel_c = rel_m = ""
        if res["backend"] == "torch":
            base[key] = res
        elif key in base:
            rel_t = f"{res['best_s'] / base[key]['best_s']:.2f}×"
            rel_c = f"{res['cpu_best_s'] / base[key]['cpu_best_s']:.2f}×"
            rel_m = f"{res['peak_mb'] / max(base[key]['peak_mb'], 1e-9):.2f}×"
        print(f"| {dev} | {res['backend']} | {res['n']} | {res['width']}x{res['height']} "
              f"| {1e3 * res['best_s']:.1f} | {1e3 * res['median_s']:.1f} "
              f"| {1e3 * res['fwd_nograd_s']:.1f} | {1e3 * res['cpu_best_s']:.1f} "
              f"| {res['peak_mb']:.0f} | {res['alpha_mean']:.2f} "
              f"| {'' if bar is None else f'{1e3 * bar:.0f}'} | {rel_t} | {rel_c} | {rel_m} |",
              flush=True)


if __name__ == "__main__":
    main()
