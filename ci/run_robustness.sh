#!/usr/bin/env bash
# Robustness sweeps of SPEC §7 (noise / action delay / parameter delay, srl_mpc, N = 15, seed 100)
# on 2 CPU cores: 2 worker processes of 1 thread each, cells split between them.
#
#   ci/run_robustness.sh [EPISODES] [OUT_DIR] [--check] [more lightning_jobs/robustness.py options]
#
#   EPISODES  episodes per cell (default 100, the paper's protocol)
#   OUT_DIR   output directory (default outputs/robustness): robustness.csv, robustness.md, plots
#   --check   exit 3 if a cell's success falls below ci/robustness_thresholds.yaml
#
# e.g. `ci/run_robustness.sh 2 /tmp/rob --controller manual_mpc --robots 4 --max-steps 40` is the
# smoke run of tests/test_robustness.py. MLflow: sqlite:///mlflow.db in the working directory
# unless MLFLOW_TRACKING_URI is set. Exit status: that of lightning_jobs/robustness.py.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
EPISODES=100
OUT_DIR=outputs/robustness
if [[ $# -gt 0 && "$1" != -* ]]; then EPISODES="$1"; shift; fi
if [[ $# -gt 0 && "$1" != -* ]]; then OUT_DIR="$1"; shift; fi
if ! [[ "$EPISODES" =~ ^[1-9][0-9]*$ ]]; then
    echo "run_robustness.sh: EPISODES=$EPISODES must be a positive integer" >&2
    exit 2
fi

# One thread per worker process: the QP solver and GEOS are single-threaded, so two processes use
# the two cores better than one process with two torch threads.
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 NUMEXPR_NUM_THREADS=1
if [[ -n "${PYTHON:-}" ]]; then
    PY="$PYTHON"
elif [[ -x "$ROOT/.venv/bin/python" ]]; then
    PY="$ROOT/.venv/bin/python"
else
    PY=python3
fi
exec "$PY" "$ROOT/lightning_jobs/robustness.py" --episodes "$EPISODES" --out "$OUT_DIR" \
    --workers 2 --threads 1 "$@"
