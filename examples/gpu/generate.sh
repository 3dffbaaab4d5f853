#!/usr/bin/env bash
# The training set's generation alone, timed (issue #4's figure: 5000 samples within 10 minutes
# on the GPU machine), when a session has too little device time for the whole pipeline.
# GEN_DEVICE=cuda with GEN_BATCH=256 times the batched path (solves on the GPU). GEN_LIMIT
# (seconds) stops it early; the samples written by then (whole shards, from the manifest) and
# the time taken still give the rate.
source "$(dirname "$0")/common.sh"
dir=$DATA/${GEN_DIR:-train}
log "generate ${NUM_TRAIN:-5000} samples, ${GEN_WORKERS:-15} workers, ${GEN_DEVICE:-cpu} batch ${GEN_BATCH:-1}"
t0=$(date +%s.%N)
timeout ${GEN_LIMIT:-570} python3 -m banet.cli generate --num-samples ${NUM_TRAIN:-5000} --out $dir \
  --seed 1 --workers ${GEN_WORKERS:-15} --device ${GEN_DEVICE:-cpu} \
  --batch-size ${GEN_BATCH:-1} --no-progress 2>&1 | grep -v "^Module" | tail -16 | tee "$OUT/generate_${GEN_DIR:-train}.txt"
python3 - "$dir/manifest.json" "$t0" <<'PY' 2>&1 | tee -a "$OUT/generate_${GEN_DIR:-train}.txt"
import json, sys, time
dt = time.time() - float(sys.argv[2])
try:
    m = json.load(open(sys.argv[1]))
except FileNotFoundError:
    sys.exit(f"no shard written in {dt:.0f} s")
n = sum(s["count"] for s in m["shards"])
print(f"{n} of {m['num_samples']} samples written in {dt:.0f} s ({n / dt:.2f} samples/s, wall, with start-up)")
PY
cp $dir/manifest.json "$OUT/${GEN_DIR:-train}_manifest.json" 2>/dev/null
log done
