#!/usr/bin/env bash
# VaVAM + OPTED at 2,000 generated target scenes, then its score on the 200 held-out ones.
set -euo pipefail
cd /work/main
R=runs/gen/vavam-opted-2000
scripts/opted finetune --run-dir $R --student checkpoints/student-vavam/student.pt \
  --scenes gen:target:2000 --epochs 1 --scenes-per-iteration 32 --threads 1 \
  --label-window scored --seed 0 >> $R.log 2>&1
scripts/opted evaluate --policy student --checkpoint $R/student.pt --scenes gen:target:200:1000 \
  --out $R/gen-eval > $R-val.log 2>&1
