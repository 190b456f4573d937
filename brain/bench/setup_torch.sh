#!/usr/bin/env bash
# Creates (once) a Python venv with CPU-capable torch + torchvision for the PyTorch ACT benchmark
# peer (brain/bench/act_torch.py). Benchmark only: never used by CI or the tests.
# Usage: setup_torch.sh [VENV]   (default /root/.cache/bilat-torch-venv). Idempotent.
# Plain PyPI torch is ~5 GB: it imports only with its nvidia/cuda wheels present, even on a
# CPU-only machine (see shared/NOTES.md, "PyTorch as a benchmark peer").
set -euo pipefail
VENV="${1:-/root/.cache/bilat-torch-venv}"
PY="$VENV/bin/python"
if [ -x "$PY" ] && "$PY" -c 'import torch, torchvision' 2>/dev/null; then
    echo "torch venv ready at $VENV: $("$PY" -c 'import torch, torchvision; print("torch", torch.__version__, "torchvision", torchvision.__version__)')"
    exit 0
fi
mkdir -p "$(dirname "$VENV")"
[ -x "$PY" ] || python3 -m venv "$VENV"
"$PY" -m pip install --quiet --upgrade pip
"$PY" -m pip install --quiet torch torchvision
"$PY" -c 'import torch, torchvision; print("torch", torch.__version__, "torchvision", torchvision.__version__)'
echo "torch venv ready at $VENV"
