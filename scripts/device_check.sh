#!/usr/bin/env bash
# One prepared check for a machine with an NVIDIA GPU (issue 16, item 4), under 8 minutes:
#   1. set-up exactly as the README says for GPU users (only when .venv is missing: a venv, the
#      CUDA build of torch, gsplat, then scripts/setup.sh; otherwise scripts/setup.sh alone);
#   2. the CUDA-marked tests (gsplat parity included): pytest -m cuda;
#   3. scripts/benchmark_render.py --device cuda;
#   4. scripts/benchmark_speed.py at the paper's settings (675×540, 25 mapping iterations,
#      N_t = 1000) on one synthetic sequence;
#   5. `endomd-batch process` on the demo cohort with --devices cuda:0 (into --out, not outputs/);
# then prints one table: FPS, tracking and mapping s/frame, peak GPU memory (torch's peak
# allocation for the benchmark; nvidia-smi's peak used memory for the process run).
#
#   bash scripts/device_check.sh [--out DIR] [--frames N] [--dry-run]
#
# --dry-run runs the same pipeline on the CPU at toy sizes (no GPU needed): argument handling,
# the benchmark JSON and the table printer, with the CUDA tests and the process step skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=/tmp/endomd-device-check
FRAMES=40
DRY=0
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT="$2"; shift 2 ;;
    --frames) FRAMES="$2"; shift 2 ;;
    --dry-run) DRY=1; shift ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "device_check: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$FRAMES" in ''|*[!0-9]*) echo "device_check: --frames must be a positive integer" >&2; exit 2 ;; esac
mkdir -p "$OUT"
VPY=.venv/bin/python
T0=$(date +%s)
step() { echo; echo "== [$(( $(date +%s) - T0 )) s] $*"; }

step "set-up"
if [ "$DRY" = 0 ] && [ ! -x "$VPY" ]; then
  # the README's GPU set-up, verbatim
  python3 -m venv .venv
  .venv/bin/pip install torch
  .venv/bin/pip install gsplat
fi
bash scripts/setup.sh
if [ "$DRY" = 0 ]; then
  if ! "$VPY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "device_check: torch in .venv sees no CUDA device (install the CUDA build, see README)" >&2
    exit 2
  fi
  "$VPY" -c "import torch; print('torch', torch.__version__, 'CUDA', torch.version.cuda, torch.cuda.get_device_name(0))"
  "$VPY" -c "import gsplat; print('gsplat', gsplat.__version__)" || echo "gsplat: not importable"
fi

# peak GPU memory as nvidia-smi sees it, sampled every 200 ms for the whole check
SMI_LOG="$OUT/nvidia_smi.csv"
: > "$SMI_LOG"
SMI_PID=""
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=timestamp,memory.used --format=csv,noheader,nounits -lms 200 \
    > "$SMI_LOG" 2>/dev/null &
  SMI_PID=$!
fi
cleanup() { if [ -n "$SMI_PID" ]; then kill "$SMI_PID" 2>/dev/null || true; fi; }
trap cleanup EXIT
mark() { date +%s.%N > "$OUT/mark_$1"; }

step "CUDA-marked tests"
if [ "$DRY" = 0 ]; then
  timeout 240 "$VPY" -m pytest -q -m cuda tests/ | tail -n 15 || echo "device_check: CUDA tests FAILED"
else
  echo "(dry run: skipped)"
fi

step "render benchmark"
if [ "$DRY" = 0 ]; then
  timeout 150 "$VPY" scripts/benchmark_render.py --device cuda --reps 3 | tee "$OUT/render.md" \
    || echo "device_check: render benchmark FAILED"
else
  timeout 150 "$VPY" scripts/benchmark_render.py --device cpu --reps 1 --cases 2000x84x68 \
    | tee "$OUT/render.md"
fi

step "SLAM speed at the paper's settings"
if [ "$DRY" = 0 ]; then
  SPEED=(--devices cuda --width 675 --height 540 --iterations 25 --frames "$FRAMES"
         --set decomposition.transient_per_frame=1000)
else
  SPEED=(--devices cpu --backends cpp --width 84 --height 68 --iterations 2 --frames 6)
fi
timeout 240 "$VPY" scripts/benchmark_speed.py "${SPEED[@]}" --json "$OUT/speed.json" \
  || echo "device_check: speed benchmark FAILED"

step "process the demo cohort on cuda:0"
rm -f "$OUT/mark_process_start" "$OUT/mark_process_end"
if [ "$DRY" = 0 ]; then
  "$VPY" - "$OUT" <<'PY'
import sys
from pathlib import Path
import yaml
out = Path(sys.argv[1])
m = yaml.safe_load(Path("manifests/demo.yaml").read_text())
m["dataset_root"] = str(out / "demo_data")
m["output_root"] = str(out / "demo_out")
m["config"] = str(Path("configs/cpu.yaml").resolve())
(out / "demo.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
PY
  mark process_start
  timeout 300 .venv/bin/endomd-batch process "$OUT/demo.yaml" --devices cuda:0 --force \
    | tail -n 12 || echo "device_check: process FAILED"
  mark process_end
else
  echo "(dry run: skipped)"
fi

step "summary"
"$VPY" - "$OUT" "$DRY" <<'PY'
import csv, datetime, json, sys
from pathlib import Path

out, dry = Path(sys.argv[1]), sys.argv[2] == "1"


def fmt(v, f):
    return "—" if v is None else format(v, f)


def smi_peak(t0=None, t1=None):
    """Peak nvidia-smi memory.used (MiB) in [t0, t1] (epoch seconds), or over the whole log."""
    peak = None
    for line in (out / "nvidia_smi.csv").read_text().splitlines():
        try:
            ts, mem = [x.strip() for x in line.split(",")]
            t = datetime.datetime.strptime(ts, "%Y/%m/%d %H:%M:%S.%f").timestamp()
        except ValueError:
            continue
        if (t0 is None or t >= t0) and (t1 is None or t <= t1):
            peak = max(peak or 0.0, float(mem))
    return peak


rows = []
sp = out / "speed.json"
if sp.is_file():
    s = json.loads(sp.read_text())
    for r in s["rows"]:
        rows.append((f"benchmark_speed {s['width']}×{s['height']}, {s['iterations']} it "
                     f"({r['device']}, {r['backend']})", r["fps"], r["tracking_s"], r["mapping_s"],
                     r["peak_cuda_mb"], "torch peak allocated"))
demo = out / "demo_out"
if demo.is_dir():
    track = mapping = 0.0
    n = 0
    for f in sorted(demo.glob("*/frames.csv")):
        with f.open() as fh:
            fr = list(csv.DictReader(fh))[1:]
        track += sum(float(r["track_ms"]) for r in fr) / 1000
        mapping += sum(float(r["map_ms"]) for r in fr) / 1000
        n += len(fr)
    t0 = t1 = None
    if (out / "mark_process_start").is_file() and (out / "mark_process_end").is_file():
        t0 = float((out / "mark_process_start").read_text())
        t1 = float((out / "mark_process_end").read_text())
    wall = None if t0 is None else t1 - t0
    if n:
        rows.append((f"process demo --devices cuda:0 ({n} frames, wall {fmt(wall, '.0f')} s)",
                     n / max(track + mapping, 1e-9), track / n, mapping / n, smi_peak(t0, t1),
                     "nvidia-smi peak used"))
elif dry:
    rows.append(("process demo --devices cuda:0", None, None, None, None, "dry run: skipped"))
print("| run | FPS | tracking (s/frame) | mapping (s/frame) | peak GPU memory (MiB) | memory source |")
print("|---|---|---|---|---|---|")
for name, fps, tr, mp, mem, src in rows:
    print(f"| {name} | {fmt(fps, '.2f')} | {fmt(tr, '.3f')} | {fmt(mp, '.3f')} | {fmt(mem, '.0f')} | {src} |")
if not rows:
    print("device_check: nothing to summarise (every step failed)")
    sys.exit(1)
PY
echo "device_check: done in $(( $(date +%s) - T0 )) s (results in $OUT)"
