#!/bin/bash
# usage: results/teacher-generalisation/commands/evaluate.sh NAME CHECKPOINT : womd-v2:val and ngsim:val (AlpaSim), womd-v2:val (paper rules)
name=$1; ck=$2; R=results/teacher-generalisation
for set in womd-v2:val ngsim:val; do
  tag=$(echo $set | tr ':' '-')
  [ -f $R/$name-$tag.json ] || scripts/opted evaluate --policy teacher --checkpoint $ck --scenes $set --per-scene --name $name --out $R/$name-$tag 2>&1 | grep -E "^\| $name|outcomes"
done
[ -f $R/$name-womd-v2-val-paper.json ] || scripts/opted evaluate --policy teacher --checkpoint $ck --scenes womd-v2:val --events pufferdrive --corridor-m inf --per-scene --name $name --out $R/$name-womd-v2-val-paper 2>&1 | grep -E "^\| $name|outcomes"
