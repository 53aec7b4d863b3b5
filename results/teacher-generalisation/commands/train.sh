#!/bin/bash
# usage: results/teacher-generalisation/commands/train.sh NAME SEED BC_COEF [extra flags...]
name=$1; seed=$2; bc=$3; shift 3
scripts/opted train-teacher --run-dir runs/t29-$name-s$seed --iterations 600 --threads 1 --checkpoint-every 10 --lr 5e-4 --minibatches 8 --init-from checkpoints/teacher-attention/teacher.pt --bc-coef $bc --anneal-lr --seed $seed --scenes gen:target:200+womd-v2:train+ngsim:train:150 --bc-scenes womd-v2:train+ngsim:train:150 "$@" > runs/t29-$name-s$seed.log 2>&1
