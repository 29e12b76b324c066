#!/usr/bin/env bash
# Create (or reuse) a virtual environment with svblur and its test extra.
# Usage: bash scripts/setup_env.sh [VENV_DIR]   (default .venv)
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${1:-.venv}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
py="$venv/bin/python"
# Prefer the CPU wheel of torch on local disk: a plain `pip install torch` may pull a multi-GB
# CUDA build. Any torch >= 2.1 that is already installed is kept.
if ! "$py" -c "import torch" >/dev/null 2>&1; then
  wheel=$(ls /opt/wheels/torch-*+cpu-*.whl 2>/dev/null | head -n 1 || true)
  if [ -n "$wheel" ]; then
    "$py" -m pip install -q "$wheel"
  else
    "$py" -m pip install -q torch
  fi
fi
"$py" -m pip install -q -e ".[test]"
"$py" -c "import torch, svblur; print('svblur', svblur.__version__, '| torch', torch.__version__)"
echo "activate it to get svblur-simulate and svblur-demo on PATH: source $venv/bin/activate"
