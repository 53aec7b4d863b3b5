#!/bin/bash
# usage: runs/probe_long.sh NAME TEACHER EPOCHS SEED...
name=$1; teacher=$2; ep=$3; shift 3
for s in "$@"; do
  d=runs/p30-$name-e$ep-s$s
  [ -f $d/eval.json ] && continue
  scripts/opted finetune --run-dir $d --method opted --student checkpoints/student-ltf/student.pt --teacher $teacher --scenes womd-v2:train --eval-scenes womd-v2:val --epochs $ep --threads 1 --seed $s > $d.log 2>&1
done
