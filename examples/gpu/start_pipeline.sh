#!/usr/bin/env bash
# Sourced by call2.sh and call3.sh: start pipeline.sh detached (setsid, so that it outlives the
# call) from a copy of the project in /tmp/proj. Its inputs, TRAIN_PACK (a file) and
# RESUME_FROM (a folder), are copied to /tmp/inputs first: the next call's transfer may replace
# the working tree they came in. PIPE_MINUTES: minutes from now by which training must end.
rm -rf /tmp/proj /tmp/inputs && mkdir -p /tmp/proj /tmp/inputs
cp -r banet dissect_env robots agents examples tests pyproject.toml /tmp/proj/
if [ -n "${TRAIN_PACK:-}" ]; then
  cp "$TRAIN_PACK" /tmp/inputs/train.npz && export TRAIN_PACK=/tmp/inputs/train.npz || return 1
fi
if [ -n "${RESUME_FROM:-}" ]; then
  cp -r "$RESUME_FROM" /tmp/inputs/resume && export RESUME_FROM=/tmp/inputs/resume || return 1
fi
export PIPE_DEADLINE=$(python3 -c "import time; print(int(time.time() + 60 * float('${PIPE_MINUTES:-19}')))") || return 1
# nice: the machine's own agent (transfers, the next call) keeps a share of the 16 cores.
(cd /tmp/proj && GEN_WORKERS=${GEN_WORKERS:-13} setsid nohup nice -n 10 bash examples/gpu/pipeline.sh > /tmp/pipeline.log 2>&1 < /dev/null &)
log "pipeline started, training ends by $(date -d @$PIPE_DEADLINE +%T)"
