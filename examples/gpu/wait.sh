#!/usr/bin/env bash
# Calls 3, 4, ...: wait for the pipeline (up to WAIT_SECONDS, or until it is done or has failed
# for good, the "failed:" lines of pipeline.sh), then bring back its logs and the best weights.
source "$(dirname "$0")/common.sh"
end=$(( $(date +%s) + ${WAIT_SECONDS:-560} ))
while [ $(date +%s) -lt $end ] && ! grep -q -E "done|failed:" /tmp/pipe/state 2>/dev/null; do sleep 10; done
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv
source "$(dirname "$0")/collect.sh"
