#!/usr/bin/env bash
# After the pipeline (all 16 CPUs free): the vector env on CUDA, in one process and sharded over
# worker processes. A small run first compiles the CUDA kernels once, so that the shards load
# them from the cache instead of compiling them side by side.
source "$(dirname "$0")/common.sh"
T0=$(date +%s)
step() { if [ $(( $(date +%s) - T0 )) -lt ${STEP_LIMIT:-400} ]; then timeout "$@"; else echo "skipped (no time left): $*"; fi; }
bench() { python3 examples/bench_env.py --vector --device cuda "$@" 2>&1 | grep -v "^Module" | tail -8; }
log "compile the CUDA kernels"
step 120 bench --num-envs 4 --steps 2 --tissue-pool 4 | tail -2
log "vector env on CUDA, ${SHARDS:-14} shards"
step 240 bench --num-envs ${NUM_ENVS:-1024} --shards ${SHARDS:-14} --steps ${STEPS:-20} --tissue-pool 256 --pool-workers 15 | tee "$OUT/bench_env_sharded_cuda.txt"
log "vector env on CUDA, one process"
step 150 bench --num-envs 256 --steps 10 --tissue-pool 256 --pool-workers 15 | tee "$OUT/bench_env_cuda.txt"
log done
