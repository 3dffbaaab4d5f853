# Sourced by the callN.sh scripts: paths and environment on the GPU machine.
set -uo pipefail
export OUT=${OUT:-out/gpu}
mkdir -p "$OUT"
export PYTHONPATH=$PWD:/tmp/pylib:/tmp/warp/site:${PYTHONPATH:-}
export PYTHONUNBUFFERED=1
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
DATA=${DATA:-/tmp/banet-data}
RUN=${RUN:-/tmp/banet-run}
DEV=${DEV:-cuda}
log() { echo "== $(date +%T) $*"; }
