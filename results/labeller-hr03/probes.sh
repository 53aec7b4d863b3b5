#!/usr/bin/env bash
# OPTED probes (womd:fit -> womd:val) with the HR 0.3 labeller: S (student) N (seed).
set -euo pipefail
cd /work/main
S=$1; N=$2
R=runs/val/$S-opted-hr03-s$N
scripts/opted finetune --run-dir $R --student checkpoints/student-$S/student.pt \
  --teacher runs/labeller-hr03/teacher.pt --scenes womd:fit --epochs 2 --scenes-per-iteration 32 \
  --threads 1 --label-window scored --seed $N > $R.log 2>&1
scripts/opted evaluate --policy student --checkpoint $R/student.pt --scenes womd:val \
  --out $R/womd-val > $R-val.log 2>&1
