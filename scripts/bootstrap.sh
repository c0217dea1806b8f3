#!/usr/bin/env bash
# One-step set-up on a fresh machine: a virtual environment in .venv with the project
# and everything its tests, benchmark and CPU training path need. Idempotent.
#
#   PIDTUNE_EXTRAS   extras to install (default: server,bench,train,dev)
#   PYTHON           interpreter to build the venv from (default: python3, >= 3.11)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
EXTRAS=${PIDTUNE_EXTRAS:-server,bench,train,dev}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
PIP=".venv/bin/python -m pip"
$PIP install -q --upgrade pip
# torch first and pinned: an unpinned torch (pulled in by transformers/trl) would
# fetch a multi-GB CUDA build; 2.13.0 resolves to the CPU build on this machine class.
if [[ ",$EXTRAS," == *",train,"* ]]; then
  $PIP install -q "torch==2.13.0"
fi
$PIP install -q -e ".[${EXTRAS}]"
.venv/bin/python -c "import jax, numpy, scipy; print('environment ready: jax', jax.__version__)"
