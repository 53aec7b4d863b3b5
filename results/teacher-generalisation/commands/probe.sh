#!/bin/bash
# usage: results/teacher-generalisation/commands/probe.sh NAME TEACHER SEED...
name=$1; teacher=$2; shift 2
for s in "$@"; do
  d=runs/p29-$name-s$s
  [ -f $d/eval.json ] && continue
  scripts/opted finetune --run-dir $d --method opted --student checkpoints/student-ltf/student.pt --teacher $teacher --scenes womd-v2:train --eval-scenes womd-v2:val --threads 1 --seed $s > $d.log 2>&1
done
