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
stamp=.venv/.endomd-installed
want=$(sha256sum pyproject.toml | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VPY" -c "import endomd_batch, torch" 2>/dev/null; then
  exit 0
fi
"$VPY" -m pip install --quiet --upgrade pip setuptools wheel >/dev/null 2>&1 || true
if ! "$VPY" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "setup: NVIDIA GPU found; installing torch ${ENDOMD_TORCH_SPEC:-torch==2.13.0} (CUDA build)" >&2
    "$VPY" -m pip install --quiet "${ENDOMD_TORCH_SPEC:-torch==2.13.0}"
  else
    echo "setup: no GPU; installing the CPU build of torch" >&2
    "$VPY" -m pip install --quiet ${ENDOMD_TORCH_SPEC:-torch==2.13.0}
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
