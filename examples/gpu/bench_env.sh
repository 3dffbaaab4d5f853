#!/usr/bin/env bash
# After the pipeline (all 16 CPUs free): the vector env on CUDA. A small run first compiles the
# CUDA kernels once, so that later runs (and shards) load them from the cache.
# RUNS (default "sharded one"), in order:
#   sharded  NUM_ENVS (1024) sub-envs in SHARDS (14) worker processes
#   one      ONE_ENVS (256) sub-envs in one process, the defaults
#   before   the same with the solver as before 2026-12-19 (--solver-before: a 60-iteration
#            Newton cap, a fixed CG tolerance, CG products over every tissue)
#   noforce  ONE_ENVS in one process with cg_forcing=False (since the evening of 2026-12-19 the
#            forcing only applies against an obstacle, so for the env's tissues this is the default)
#   big      BIG_ENVS (1024) sub-envs in one process
#   central  NUM_ENVS sub-envs in SHARDS CPU worker processes, their FEM solved in one batch by
#            the parent on the GPU (--central), every sub-env keeping its flap (--keep-tissues)
#            (time limit CENTRAL_SECONDS, default 240)
#   central_resample  the same, a new flap at every reset (the parent's solver rebuilds)
source "$(dirname "$0")/common.sh"
T0=$(date +%s)
# bench SECONDS OUTFILE ARGS...: bench_env.py on CUDA within SECONDS, if the call still has time.
bench() {
  local limit=$1 out=$2; shift 2
  if [ $(( $(date +%s) - T0 )) -ge ${STEP_LIMIT:-400} ]; then echo "skipped (no time left): $*"; return; fi
  timeout $limit python3 examples/bench_env.py --vector --device ${DEV} "$@" 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -10 | tee "$out"
}
POOL_ARGS="--tissue-pool ${POOL:-256} --pool-workers ${POOL_WORKERS:-15}"
log "compile the CUDA kernels"
bench 120 /dev/null --num-envs 4 --steps 15 --tissue-pool 4 | head -3
case " ${RUNS:-sharded one} " in *" central"*)
  log "compile the CPU kernels the central runs' shards use"
  timeout 150 python3 examples/bench_env.py --device cpu --steps 3 2>&1 | grep -v "^Module" | tail -2 ;;
esac
for run in ${RUNS:-sharded one}; do
  case $run in
    sharded) log "vector env on CUDA, ${SHARDS:-14} shards"
      bench 240 "$OUT/bench_env_sharded_cuda.txt" --num-envs ${NUM_ENVS:-1024} --shards ${SHARDS:-14} --steps ${STEPS:-30} $POOL_ARGS ;;
    one) log "vector env on CUDA, one process"
      bench 150 "$OUT/bench_env_cuda.txt" --num-envs ${ONE_ENVS:-256} --steps ${STEPS_ONE:-10} $POOL_ARGS ;;
    before) log "vector env on CUDA, one process, the solver as before (--solver-before)"
      bench 150 "$OUT/bench_env_cuda_before.txt" --num-envs ${ONE_ENVS:-256} --steps ${STEPS_ONE:-10} $POOL_ARGS --solver-before ;;
    noforce) log "vector env on CUDA, one process, a fixed CG tolerance (cg_forcing=False)"
      bench 150 "$OUT/bench_env_cuda_noforce.txt" --num-envs ${ONE_ENVS:-256} --steps ${STEPS_ONE:-10} $POOL_ARGS --solver-option cg_forcing=False ;;
    big) log "vector env on CUDA, one process, ${BIG_ENVS:-1024} sub-envs"
      bench 240 "$OUT/bench_env_cuda_big.txt" --num-envs ${BIG_ENVS:-1024} --steps ${STEPS_BIG:-10} $POOL_ARGS ;;
    central) log "vector env, ${SHARDS:-14} CPU shards, the FEM of all in one batch on CUDA, flaps kept"
      bench ${CENTRAL_SECONDS:-240} "$OUT/bench_env_central_cuda.txt" --num-envs ${NUM_ENVS:-1024} --shards ${SHARDS:-14} --central --keep-tissues --steps ${STEPS:-30} $POOL_ARGS ;;
    central_resample) log "vector env, ${SHARDS:-14} CPU shards, the FEM of all in one batch on CUDA, new flaps"
      bench 240 "$OUT/bench_env_central_resample_cuda.txt" --num-envs ${NUM_ENVS:-1024} --shards ${SHARDS:-14} --central --steps ${STEPS:-30} $POOL_ARGS ;;
    *) echo "RUNS: unknown run '$run' (expected sharded, one, before, noforce, big, central, central_resample)" ;;
  esac
done
log done
