#!/usr/bin/env bash
# Create a separate virtualenv with PyTorch (CPU) + Stable-Baselines3 + gymnasium for the
# TD3 comparisons in benchmarks/bench_td3.py (Pendulum) and benchmarks/bench_peer_tracking.py
# (the tracking task; also sbx, SB3's API on JAX, and jaxtrack itself in this environment,
# installed editable from this checkout with its [gym] extra). None of it is a jaxtrack
# dependency.
# Usage: bash benchmarks/setup_sb3_env.sh [VENV_DIR]   (default /tmp/sb3venv)
set -euo pipefail
VENV="${1:-/tmp/sb3venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet "torch==2.13.0"
"$VENV/bin/pip" install --quiet "stable-baselines3==2.9.2" gymnasium  # the versions docs/PERFORMANCE_RL.md reports
"$VENV/bin/pip" install --quiet "sbx-rl==0.28.0"  # SB3's API on JAX (bench_peer_tracking.py --libraries sbx)
"$VENV/bin/pip" install --quiet -e "$(cd "$(dirname "$0")/.." && pwd)[gym]"
"$VENV/bin/python" -c "import torch, stable_baselines3, sbx, gymnasium, jax, jaxtrack.gym_env; print('torch', torch.__version__, 'sb3', stable_baselines3.__version__, 'sbx', sbx.__version__, 'gymnasium', gymnasium.__version__, 'jax', jax.__version__)"
