#!/usr/bin/env bash
# Call 4: wait for the pipeline to finish (training, evaluation) and bring everything back.
source "$(dirname "$0")/common.sh"
end=$(( $(date +%s) + ${WAIT_SECONDS:-560} ))
while [ $(date +%s) -lt $end ] && ! grep -q "done" /tmp/pipe/state 2>/dev/null; do sleep 10; done
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv
source "$(dirname "$0")/collect.sh"
