#!/usr/bin/env bash
# Sourced at the end of calls 2-4: the pipeline's logs, weights and reports into $OUT.
cp $RUN/best.pt "$OUT/" 2>/dev/null
cp $RUN/log.csv /tmp/pipe/ 2>/dev/null
tar czf "$OUT/pipe.tgz" -C /tmp pipe 2>/dev/null
cat /tmp/pipe/state 2>/dev/null
tail -3 /tmp/pipe/train.txt 2>/dev/null
