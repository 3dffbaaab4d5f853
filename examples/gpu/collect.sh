#!/usr/bin/env bash
# Sourced at the end of calls 2-4: the pipeline's logs, weights and reports into $OUT.
cp $RUN/best.pt $RUN/ema_best.pt $RUN/ema_last.pt $RUN/*_f32.pt "$OUT/" 2>/dev/null
# What a later machine needs to resume the run (pipeline.sh's RESUME_FROM).
mkdir -p "$OUT/run" && cp $RUN/last.pt $RUN/last.optim-*.pt $RUN/config.json $RUN/log.csv "$OUT/run/" 2>/dev/null
cp $RUN/log.csv /tmp/pipe/ 2>/dev/null
tar czf "$OUT/pipe.tgz" -C /tmp pipe 2>/dev/null
cat /tmp/pipe/state 2>/dev/null
tail -3 /tmp/pipe/train.txt 2>/dev/null
cat /tmp/pipe/score.txt 2>/dev/null || true
