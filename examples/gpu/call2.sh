#!/usr/bin/env bash
# Call 2: install Warp (CUDA second half + warp-clang for CPU kernels), start the detached
# data/training pipeline (PIPELINE=0: not; call3.sh starts it from a pack), then CPU == CUDA
# tests and the GPU benchmarks.
# PIPE_MINUTES: minutes from now by which training must end (the pipeline evaluates after).
# BENCH=all (default) runs every benchmark; BENCH=env only the vector env (bench_env.sh; the
# others were measured on 2026-12-14, see the README); BENCH=gen the CPU == CUDA tests, then
# the training set's generation (generate.sh, batched on CUDA) until the call's CALL_SECONDS
# (default 590) are nearly up; BENCH=none none of them.
source "$(dirname "$0")/common.sh"
T_CALL=$(date +%s)
# Run again after clang.sh (Warp installed by an earlier call 2 of this machine), it only benchmarks.
if [ -f /tmp/warp/site/warp/bin/warp.so ]; then
  log "Warp already installed"
else
  python3 .warp-b/install.py || exit 1
fi
# .warp-b, .warp-c and the repository pass 64 MiB since 2026-12-21: carry .warp-c with the next
# call instead (`bash examples/gpu/clang.sh`) when this one is refused.
[ -f .warp-c/warp-clang.so.xz ] && { bash "$(dirname "$0")/clang.sh" || exit 1; }
# Every carried wheel folder (.wheels-b; .wheels-a too since 2026-12-23, when call 1 no longer has room for it).
for w in .wheels-*/; do
  [ -d "$w" ] && python3 -m pip install -q --no-deps --no-index --no-compile --target /tmp/pylib "$w"*.whl
done
python3 -c "import warp as wp; wp.init(); print('warp', wp.__version__, 'cpu', wp.is_cpu_available(), wp.get_cuda_devices())"
if [ "${PIPELINE:-1}" != 0 ]; then
  source "$(dirname "$0")/start_pipeline.sh" || exit 1
fi
T0=$(date +%s)
# Runs a benchmark only while the call has time left (the call must end within its 10 minutes).
step() { if [ $(( $(date +%s) - T0 )) -lt ${STEP_LIMIT:-520} ]; then timeout "$@"; else echo "skipped (no time left): $*"; fi; }
if [ "${BENCH:-all}" = none ]; then
  sleep 5; source "$(dirname "$0")/collect.sh"
  exit 0
fi
cuda_tests() { log "CPU == CUDA tests"; step 150 bash "$(dirname "$0")/cuda_tests.sh"; }
if [ "${BENCH:-all}" = gen ]; then
  cuda_tests
  GEN_DEVICE=${GEN_DEVICE:-cuda} GEN_BATCH=${GEN_BATCH:-256} GEN_LIMIT=$(( ${CALL_SECONDS:-590} - 20 - $(date +%s) + T_CALL )) \
    bash "$(dirname "$0")/generate.sh"
  exit 0
fi
if [ "${BENCH:-all}" = env ]; then
  bash "$(dirname "$0")/bench_env.sh"
  source "$(dirname "$0")/collect.sh"
  exit 0
fi
cuda_tests
log "simulator batch benchmark"
step 130 python3 examples/bench_sim.py --device cuda --batch-sizes 1,64,256,1024 2>&1 | tee "$OUT/bench_sim_cuda.txt"
log "BA-Net network latency (CUDA, with host-device copies)"
step 60 python3 examples/bench_banet.py --device cuda --configs w8x2 --paths eager fp32 fp16 bf16 --repeats 50 --warmup 10 2>&1 | tee "$OUT/bench_banet_cuda.txt"
log "prediction end to end on CUDA"
step 40 python3 -m banet.cli bench --random-weights --device cuda --repeats 50 2>&1 | tail -6 | tee -a "$OUT/bench_banet_cuda.txt"
log "BA-Net training throughput"
step 40 python3 examples/bench_banet.py --device cuda --mode train --batch 32 --configs w8x2 --paths bf16 fp32 --repeats 5 --warmup 2 2>&1 | tee -a "$OUT/bench_banet_cuda.txt"
log "sensing, IK and voxelization on CUDA"
step 40 python3 examples/bench_sensing.py --device cuda --repeats 50 2>&1 | grep -v "^Module" | tail -12 | tee -a "$OUT/bench_misc_cuda.txt"
step 30 python3 examples/bench_ik.py --device cuda --backend dh --threads 0 --seconds 1 2>&1 | tail -16 | tee -a "$OUT/bench_misc_cuda.txt"
step 30 python3 examples/bench_voxelize.py --device cuda 2>&1 | grep -v "^Module" | tail -14 | tee -a "$OUT/bench_misc_cuda.txt"
# bench_env.sh starts a benchmark only while this call can still end within its 10 minutes.
STEP_LIMIT=$(( 410 - $(date +%s) + T0 )) bash "$(dirname "$0")/bench_env.sh"
source "$(dirname "$0")/collect.sh"
log done
