#!/usr/bin/env bash
# Runs detached (setsid, started by start_pipeline.sh) across the calls on one warm GPU machine:
# the training set (generated, or unpacked from TRAIN_PACK: a pack or its parts) and the test set, a one-cycle
# schedule sized to the time left, training, evaluation.
# Reads PIPE_DEADLINE (unix time by which training must end) and GEN_WORKERS; writes /tmp/pipe/
# (logs, state) and $RUN (checkpoints); collect.sh copies what matters to $OUT in each call.
# TRAIN_ARGS (for example "--lr 1e-2") are passed on to `banet train`, GEN_ARGS (for example
# "--device cuda --batch-size 256") to the training set's `banet generate`; WIDEN (below) trains a
# wider network warm-started from the shipped one.
source "$(dirname "$0")/common.sh"
P=${PIPE:-/tmp/pipe}
mkdir -p $P
state() { echo "$(date +%T) $*" >> $P/state; }
# train_set DIR [ARGS]: the training set (seed 1) into DIR.
train_set() {
  local dir=$1; shift
  python3 -m banet.cli generate --num-samples ${NUM_TRAIN:-5000} --out $dir --seed 1 \
    --workers ${GEN_WORKERS:-13} --no-progress "$@" > $P/generate_train.txt 2>&1
}
if [ -n "${TRAIN_PACK:-}" ]; then
  # A pack made on a CPU machine (`banet pack`, see call3.sh): rebuild the shards, no solves,
  # in a folder of their own (a generated set there would refuse them).
  TRAIN=$DATA/train-pack
  state "training set from $TRAIN_PACK"
  # shellcheck disable=SC2086  # TRAIN_PACK: the pack's parts, in order
  python3 -m banet.cli unpack $TRAIN_PACK --out $TRAIN --workers ${GEN_WORKERS:-13} \
    --no-progress > $P/unpack_train.txt 2>&1 || { state "failed: unpack"; exit 1; }
  state "$(grep -E ": samples:|^banet unpack: warning" $P/unpack_train.txt)"
elif TRAIN=$DATA/train && state "training set ${GEN_ARGS:-}" && ! train_set $TRAIN ${GEN_ARGS:-}; then
  # A GEN_ARGS path that fails (say the batched CUDA one) falls back to the per-sample path, in
  # a fresh folder: its samples differ by rounding, so they must not resume the other's shards.
  [ -n "${GEN_ARGS:-}" ] || { state "failed: training set"; exit 1; }
  cp $P/generate_train.txt $P/generate_train_failed.txt
  state "training set ${GEN_ARGS} failed; per-sample"
  rm -rf $DATA/train
  train_set $DATA/train || { state "failed: training set"; exit 1; }
fi
# NUM_TEST=0: no test set and no evaluation here (the same seed gives the same test set on a CPU
# machine, where `banet evaluate` can run instead; this leaves the GPU time to training).
if [ "${NUM_TEST:-380}" != 0 ]; then
  state "test set"
  python3 -m banet.cli generate --num-samples ${NUM_TEST:-380} --out $DATA/test --seed 2 \
    --workers ${GEN_WORKERS:-13} --no-progress > $P/generate_test.txt 2>&1 || { state "failed: test set"; exit 1; }
  cp $DATA/test/manifest.json $P/test_manifest.json
fi
cp $TRAIN/manifest.json $P/train_manifest.json
# RESUME_FROM: a folder with an earlier machine's last.pt, its side files, config.json and
# log.csv (collect.sh brings them back under $OUT/run): continue that run, whose epoch count
# (and so its one-cycle schedule) is fixed by its config, on the regenerated (or unpacked)
# training set.
# One line, single spaces: TRAIN_ARGS may be written over several lines.
TRAIN_ARGS=$(printf '%s' "${TRAIN_ARGS:-}" | tr -s '[:space:]' ' ')
# WIDEN="W0 W1 ...": a wider network, started from the shipped weights made that wide by
# `banet widen` (the same logits at the start); its widths and file go to TRAIN_ARGS, also when
# resuming, whose checkpoint must match that config.
[ -n "${WIDEN:-}" ] && TRAIN_ARGS="$TRAIN_ARGS --widths $WIDEN --init-weights $DATA/wide.pt"
# flag_values --flag: the integers after --flag in TRAIN_ARGS (nothing if absent).
flag_values() { echo " $TRAIN_ARGS " | sed -nE "s/.* $1(( [0-9]+)+) .*/\1/p"; }
RESUME=
if [ -n "${RESUME_FROM:-}" ] && [ -f "$RESUME_FROM/last.pt" ]; then
  mkdir -p $RUN && cp $RESUME_FROM/* $RUN/
  EPOCHS=$(python3 -c "import json; print(json.load(open('$RUN/config.json'))['epochs'])")
  RESUME=--resume
  state "resume $RESUME_FROM: epoch $(tail -1 $RUN/log.csv | cut -d, -f1) of $EPOCHS"
else
  if [ -n "${WIDEN:-}" ]; then
    # shellcheck disable=SC2086  # WIDEN: one width per level
    python3 -m banet.cli widen --weights banet/weights/banet_default.pt --widths $WIDEN \
      --out $DATA/wide.pt >> $P/state 2>&1 || { state "failed: widen"; exit 1; }
  fi
  case " $TRAIN_ARGS " in *" --symmetries "*) PLAN_ARGS="${PLAN_ARGS:-} --symmetries" ;; esac
  case " $TRAIN_ARGS " in *" --ema-decay "*) PLAN_ARGS="${PLAN_ARGS:-} --ema" ;; esac
  for flag in --widths --convs; do  # plan_epochs.py times the architecture that will train
    values=$(flag_values $flag)
    [ -z "$values" ] || PLAN_ARGS="${PLAN_ARGS:-} $flag$values"
  done
  EPOCHS=$(python3 examples/gpu/plan_epochs.py --device $DEV --repeats ${PLAN_REPEATS:-12} ${PLAN_ARGS:-} --train $TRAIN --deadline $PIPE_DEADLINE 2>> $P/state)
fi
MINUTES=$(python3 -c "import time; print(round(max(1.0, ($PIPE_DEADLINE - time.time()) / 60), 2))")
state "train: $EPOCHS epochs, at most $MINUTES minutes"
python3 -m banet.cli train --data $TRAIN --out $RUN --device $DEV --preload --num-workers 8 \
  --no-deterministic --epochs ${EPOCHS:-40} --max-minutes $MINUTES --no-progress $RESUME $TRAIN_ARGS > $P/train.txt 2>&1 || state "train exited $?"
cp $RUN/log.csv $P/ 2>/dev/null
# The candidates in float32 on the whole validation split (the shipped weights first, so that
# each later line compares with them sample by sample), each also with its BatchNorm statistics
# estimated again in float32 (`banet calibrate`, *_f32.pt): the trainer estimates them under
# bf16 autocast, which misfit float32 inference by up to 0.03 of median DSC on 2026-12-21.
# SCORE=0: not.
if [ "${SCORE:-1}" != 0 ]; then
  state "calibrate"
  for f in best ema_best ema_last; do
    [ -f $RUN/$f.pt ] || continue
    python3 -m banet.cli calibrate --weights $RUN/$f.pt --data $TRAIN --device $DEV \
      --out $RUN/${f}_f32.pt >> $P/calibrate.txt 2>&1 || state "calibrate $f exited $?"
  done
  state "score"
  cands=$(for f in banet/weights/banet_default.pt $RUN/{best,ema_best,ema_last}{,_f32}.pt; do [ -f $f ] && echo $f; done)
  # shellcheck disable=SC2086
  python3 -m banet.cli score $cands --data $TRAIN --device $DEV --precision fp32 \
    --batch-size 16 > $P/score.txt 2>&1 || state "score exited $?"
fi
if [ "${NUM_TEST:-380}" != 0 ]; then
  state "evaluate"
  python3 -m banet.cli evaluate --test $DATA/test --weights $RUN/best.pt --out $P/eval --device $DEV \
    --workers ${EVAL_WORKERS:-15} --no-progress > $P/evaluate.txt 2>&1 || state "evaluate exited $?"
  python3 -m banet.cli inspect $DATA/test --png $P/eval/inspect_test.png > $P/inspect_test.txt 2>&1
fi
state "done"
