#!/usr/bin/env bash
# Quickstart 1: set up .venv (CPU torch from local disk when available) and run the demo:
# blur a bundled scikit-image picture with a preset lens; writes out/blurred.png and
# out/psf_field.png. Extra arguments go to the demo (see `svblur-demo --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh .venv
.venv/bin/python -m svblur.demo "$@"
