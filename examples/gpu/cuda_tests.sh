#!/usr/bin/env bash
# The CPU == CUDA tests (Warp kernels, the batched solver, sensing) into $OUT/cuda_tests.txt.
source "$(dirname "$0")/common.sh"
python3 -m pytest -q -p no:cacheprovider tests/test_cuda.py tests/test_sim_batch.py::test_cpu_equals_cuda \
  tests/test_sensing.py::test_cuda_gives_the_cpu_results 2>&1 | tail -15 | tee "$OUT/cuda_tests.txt"
