#!/usr/bin/env bash
# Sourced by call2.sh and call3.sh: start pipeline.sh detached (setsid, so that it outlives the
# call) from a copy of the project in /tmp/proj. Its inputs, TRAIN_PACK (files: a pack, or its
# parts in order) and
# RESUME_FROM (a folder), are copied to /tmp/inputs first: the next call's transfer may replace
# the working tree they came in. PIPE_MINUTES: minutes from now by which training must end.
if [ -f /tmp/pipeline.pid ] && kill -0 "$(cat /tmp/pipeline.pid)" 2>/dev/null; then
  echo "a pipeline is already running (pid $(cat /tmp/pipeline.pid)): wait for it (wait.sh)"; return 1
fi
# A fresh state file, so that wait.sh does not stop at an earlier run's "done".
rm -rf /tmp/proj /tmp/inputs "${PIPE:-/tmp/pipe}" && mkdir -p /tmp/proj /tmp/inputs || return 1
cp -r banet dissect_env robots agents examples tests pyproject.toml /tmp/proj/ || return 1
if [ -n "${TRAIN_PACK:-}" ]; then
  packs=
  for f in $TRAIN_PACK; do
    n=/tmp/inputs/train-part$(( $(wc -w <<< "$packs") + 1 )).npz
    cp "$f" "$n" || return 1
    packs="$packs $n"
  done
  export TRAIN_PACK="${packs# }"
fi
if [ -n "${RESUME_FROM:-}" ]; then
  cp -r "$RESUME_FROM" /tmp/inputs/resume || return 1
  export RESUME_FROM=/tmp/inputs/resume
fi
PIPE_DEADLINE=$(python3 -c "import time; print(int(time.time() + 60 * float('${PIPE_MINUTES:-19}')))") || return 1
export PIPE_DEADLINE
# nice: the machine's own agent (transfers, the next call) keeps a share of the 16 cores.
(cd /tmp/proj && GEN_WORKERS=${GEN_WORKERS:-13} setsid nohup nice -n 10 bash examples/gpu/pipeline.sh > /tmp/pipeline.log 2>&1 < /dev/null & echo $! > /tmp/pipeline.pid)
log "pipeline started, training ends by $(date -d @$PIPE_DEADLINE +%T)"
