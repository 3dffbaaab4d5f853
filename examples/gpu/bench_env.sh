#!/usr/bin/env bash
# After the pipeline (all 16 CPUs free): the vector env on CUDA, in one process and sharded over
# worker processes. A small run first compiles the CUDA kernels once, so that the shards load
# them from the cache instead of compiling them side by side.
source "$(dirname "$0")/common.sh"
T0=$(date +%s)
# bench SECONDS ARGS...: bench_env.py on CUDA within SECONDS, if the call still has time left.
bench() {
  local limit=$1; shift
  if [ $(( $(date +%s) - T0 )) -ge ${STEP_LIMIT:-400} ]; then echo "skipped (no time left): $*"; return; fi
  timeout $limit python3 examples/bench_env.py --vector --device ${DEV} "$@" 2>&1 | grep -v "^Module" | tail -8
}
log "compile the CUDA kernels"
bench 120 --num-envs 4 --steps 15 --tissue-pool 4 | head -3
log "vector env on CUDA, ${SHARDS:-14} shards"
bench 240 --num-envs ${NUM_ENVS:-1024} --shards ${SHARDS:-14} --steps ${STEPS:-30} --tissue-pool ${POOL:-256} --pool-workers ${POOL_WORKERS:-15} | tee "$OUT/bench_env_sharded_cuda.txt"
log "vector env on CUDA, one process"
bench 150 --num-envs ${ONE_ENVS:-256} --steps ${STEPS_ONE:-10} --tissue-pool ${POOL:-256} --pool-workers ${POOL_WORKERS:-15} | tee "$OUT/bench_env_cuda.txt"
log done
