#!/usr/bin/env bash
# OPTED with the log-replaying teacher (an ablation of the learned teacher), LTF, fit -> val.
set -euo pipefail
cd /work/main
S=${1:-ltf}; N=${2:-0}
R=runs/val/$S-opted-logteacher-s$N
scripts/opted finetune --run-dir $R --student checkpoints/student-$S/student.pt --teacher log \
  --scenes womd:fit --epochs 2 --scenes-per-iteration 32 --threads 1 --label-window scored \
  --seed $N > $R.log 2>&1
scripts/opted evaluate --policy student --checkpoint $R/student.pt --scenes womd:val \
  --out $R/womd-val > $R-val.log 2>&1
