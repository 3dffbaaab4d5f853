#!/usr/bin/env bash
# The training set's generation alone, timed (issue #4's figure: 5000 samples within 10 minutes
# on the GPU machine), when a session has too little device time for the whole pipeline.
source "$(dirname "$0")/common.sh"
log "generate ${NUM_TRAIN:-5000} samples, ${GEN_WORKERS:-15} workers"
timeout ${GEN_LIMIT:-570} python3 -m banet.cli generate --num-samples ${NUM_TRAIN:-5000} --out $DATA/train \
  --seed 1 --workers ${GEN_WORKERS:-15} --no-progress 2>&1 | grep -v "^Module" | tail -16 | tee "$OUT/generate_train.txt"
cp $DATA/train/manifest.json "$OUT/train_manifest.json" 2>/dev/null
log done
