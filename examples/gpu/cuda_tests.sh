#!/usr/bin/env bash
# The CUDA tests (CPU == CUDA for the Warp kernels, the batched solver, sensing: every test the
# CPU suite skips for want of a GPU, selected by name) into $OUT/cuda_tests.txt.
source "$(dirname "$0")/common.sh"
python3 -m pytest -q -p no:cacheprovider -rs tests/test_cuda.py tests/test_sim_batch.py tests/test_sensing.py \
  -k cuda > "$OUT/cuda_tests.txt" 2>&1
tail -15 "$OUT/cuda_tests.txt"
