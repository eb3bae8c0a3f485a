#!/usr/bin/env bash
# Create a separate virtualenv with PyTorch (CPU) + Stable-Baselines3 + gymnasium for the
# TD3 comparison in benchmarks/bench_td3.py. This environment is NOT a jaxtrack dependency.
# Usage: bash benchmarks/setup_sb3_env.sh [VENV_DIR]   (default /tmp/sb3venv)
set -euo pipefail
VENV="${1:-/tmp/sb3venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet "torch==2.13.0"
"$VENV/bin/pip" install --quiet stable-baselines3 gymnasium
"$VENV/bin/python" -c "import torch, stable_baselines3, gymnasium; print('torch', torch.__version__, 'sb3', stable_baselines3.__version__, 'gymnasium', gymnasium.__version__)"
