#!/usr/bin/env bash
# The training set's generation alone, timed (issue #4's figure: 5000 samples within 10 minutes
# on the GPU machine), when a session has too little device time for the whole pipeline.
# GEN_DEVICE=cuda with GEN_BATCH=256 times the batched path (solves on the GPU).
source "$(dirname "$0")/common.sh"
log "generate ${NUM_TRAIN:-5000} samples, ${GEN_WORKERS:-15} workers, ${GEN_DEVICE:-cpu} batch ${GEN_BATCH:-1}"
timeout ${GEN_LIMIT:-570} python3 -m banet.cli generate --num-samples ${NUM_TRAIN:-5000} --out $DATA/${GEN_DIR:-train} \
  --seed 1 --workers ${GEN_WORKERS:-15} --device ${GEN_DEVICE:-cpu} \
  --batch-size ${GEN_BATCH:-1} --no-progress 2>&1 | grep -v "^Module" | tail -16 | tee "$OUT/generate_${GEN_DIR:-train}.txt"
cp $DATA/${GEN_DIR:-train}/manifest.json "$OUT/${GEN_DIR:-train}_manifest.json" 2>/dev/null
log done
