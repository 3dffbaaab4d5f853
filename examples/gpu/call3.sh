#!/usr/bin/env bash
# Call 3, after call 1 and call 2 with PIPELINE=0 BENCH=none (Warp installed, nothing started):
# start the pipeline on the training set of a pack made on a CPU machine (TRAIN_PACK, from
# `banet pack`; about 30 MB for 5000 samples, so it cannot ride with Warp's halves; or its parts
# in order, separated by spaces, each carried by a call of its own: `banet pack --shards`), which the
# GPU machine rebuilds in about a minute instead of simulating it for eight. Then the CPU ==
# CUDA tests (CUDA_TESTS=0: not) and a wait like wait.sh (WAIT_SECONDS).
source "$(dirname "$0")/common.sh"
[ "$(wc -w <<< "${TRAIN_PACK:-}")" -gt 0 ] || { echo "TRAIN_PACK: expected a pack file (or its parts), got nothing"; exit 1; }
for f in $TRAIN_PACK; do
  [ -f "$f" ] || { echo "TRAIN_PACK: expected pack files, '$f' is not one"; exit 1; }
done
python3 -c "import warp" 2>/dev/null || { echo "Warp is not installed here: run calls 1 and 2 first"; exit 1; }
source "$(dirname "$0")/start_pipeline.sh" || { echo "the pipeline did not start"; exit 1; }
[ "${CUDA_TESTS:-1}" != 0 ] && timeout 200 bash "$(dirname "$0")/cuda_tests.sh"
bash "$(dirname "$0")/wait.sh"
