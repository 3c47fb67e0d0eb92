#!/usr/bin/env bash
# One-step set-up: a virtual environment .venv at the repository root with endomd-batch installed.
#
# torch comes first so that pip never resolves it on its own: on a machine without an NVIDIA GPU
# we install the CPU build (torch==2.13.0, which this project's machines keep as a local wheel);
# GPU users install the CUDA build of their choice into .venv first (see README), and this script
# keeps whatever torch is already there. Idempotent: a second run only re-checks.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
# --test (the README's test command and .ci/run): the tests also need Debian's chromium, the
# headless browser the HTML report is tested in. The demo does not, so it is only installed here.
if [ "${1:-}" = "--test" ] && ! command -v chromium >/dev/null 2>&1; then
  echo "setup: installing Debian's chromium (headless browser for the report test)" >&2
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  if ! { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
         --no-install-recommends chromium >/dev/null; }; then
    echo "setup: could not install chromium with apt-get; install it and rerun" >&2
    exit 1
  fi
fi
stamp=.venv/.endomd-installed
want=$(sha256sum pyproject.toml | cut -c1-16)
# The fused CPU rasterizer (endomd_batch/splat/csrc): compiled here, on this machine, into
# .venv/torch_extensions (torch's extension mechanism: ninja + the system C++ compiler; nothing
# prebuilt is downloaded). Up to date: a no-op. If it fails, the tool says so once at run time and
# renders with the PyTorch backend; with --test (CI) a failed build is an error.
build_kernel() {
  if ! "$VPY" -c "from endomd_batch.splat.raster_cpp import build_kernel; build_kernel()" \
       >.venv/kernel-build.log 2>&1; then
    tail -n 20 .venv/kernel-build.log >&2
    echo "setup: building the fused CPU rasterizer failed (log: .venv/kernel-build.log);" \
         "the PyTorch renderer will be used" >&2
    if [ "${1:-}" = "--test" ]; then exit 1; fi
  fi
}
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VPY" -c "import endomd_batch, torch" 2>/dev/null; then
  build_kernel "${1:-}"
  exit 0
fi
"$VPY" -m pip install --quiet --upgrade pip setuptools wheel >/dev/null 2>&1 || true
if ! "$VPY" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "setup: NVIDIA GPU found; installing torch ${ENDOMD_TORCH_SPEC:-torch==2.13.0} (CUDA build)" >&2
    "$VPY" -m pip install --quiet "${ENDOMD_TORCH_SPEC:-torch==2.13.0}" numpy
  else
    echo "setup: no GPU; installing the CPU build of torch" >&2
    "$VPY" -m pip install --quiet ${ENDOMD_TORCH_SPEC:-torch==2.13.0} numpy
    if "$VPY" -c "import torch, sys; sys.exit(0 if torch.version.cuda is None else 1)"; then :; else
      echo "setup: warning: the torch that was installed is a CUDA build; on a CPU-only machine" \
           "install a CPU wheel first (ENDOMD_TORCH_SPEC=... or pip install into .venv)" >&2
    fi
  fi
fi
log=.venv/install.log
if ! "$VPY" -m pip install -e ".[dev]" >"$log" 2>&1; then
  tail -n 40 "$log" >&2
  echo "setup: installing endomd-batch failed (full log: $log)" >&2
  exit 1
fi
echo "$want" > "$stamp"
echo "setup: compiling the fused CPU rasterizer (once; about a minute)" >&2
build_kernel "${1:-}"
