#!/usr/bin/env bash
# Sourced at the end of calls 2-4: the pipeline's logs, weights and reports into $OUT.
# A call brings back at most 8 files of 16 MiB, 64 MiB in all, and the defaults here make 12
# (the device tool names those left out): CANDIDATES names the weights to copy (all six by
# default; 12.4 MiB each for the default model since 2026-12-22, so name at most four) and
# RESUME_FILES=0 leaves out what a later machine needs to resume: last.pt and its side files,
# each under 16 MiB (banet.train splits them), about 50 MiB in four files for the default
# model with --ema-decay, so a call brings back either those and one candidate or the candidates.
for f in ${CANDIDATES:-best ema_best ema_last best_f32 ema_best_f32 ema_last_f32}; do
  [ -f $RUN/$f.pt ] && cp $RUN/$f.pt "$OUT/" || echo "collect: no $RUN/$f.pt (yet)"
done
if [ "${RESUME_FILES:-1}" = 1 ] && [ -f $RUN/last.pt ]; then  # pipeline.sh's RESUME_FROM
  # The run may save its next epoch meanwhile: copy last.pt, then exactly the files it names.
  python3 "$(dirname "${BASH_SOURCE[0]}")/copy_checkpoint.py" $RUN "$OUT/run" \
    || echo "collect: no complete checkpoint of $RUN copied"
fi
cp $RUN/log.csv /tmp/pipe/ 2>/dev/null
tar czf "$OUT/pipe.tgz" -C /tmp pipe 2>/dev/null
cat /tmp/pipe/state 2>/dev/null
tail -3 /tmp/pipe/train.txt 2>/dev/null
cat /tmp/pipe/score.txt 2>/dev/null || true
