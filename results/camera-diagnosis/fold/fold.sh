#!/bin/bash
# The other fold of the train split: fine-tune on womd:val, score on womd:fit (69 episodes), to
# see whether val's ranking (OPTED under base) holds on both folds. Each job waits for a free core
# (at most two fine-tunes / evaluations at once).
cd /work/main; mkdir -p runs/fold
slot() {  # wait until fewer than 2 jobs run, atomically with the start of ours
  exec 9>/tmp/opted-slot.lock; flock 9
  while [ "$(pgrep -fc 'opted_trainer.cli (finetune|evaluate)')" -ge 2 ]; do sleep 15; done
}
base() {  # student
  local n=runs/fold/$1-base
  [ -f $n.json ] && return
  slot; (scripts/opted evaluate --policy student --checkpoint checkpoints/student-$1/student.pt \
    --scenes womd:fit --out $n > $n.log 2>&1) & sleep 20; flock -u 9; wait
}
probe() {  # student method seed
  local n=runs/fold/$1-$2-s$3
  [ -f $n/womd-fit.json ] && return
  slot; (scripts/opted finetune --run-dir $n --student checkpoints/student-$1/student.pt \
    --scenes womd:val --epochs 2 --scenes-per-iteration 32 --threads 1 --label-window scored \
    --seed $3 --method $2 > $n.log 2>&1 &&
  scripts/opted evaluate --policy student --checkpoint $n/student.pt --scenes womd:fit \
    --out $n/womd-fit >> $n.log 2>&1) & sleep 20; flock -u 9; wait
}
(base ltf; probe ltf opted 0; probe ltf bc 0; probe vavam opted 0) &
(sleep 5; base vavam; probe ltf opted 1; probe ltf bc 1; probe vavam bc 0) &
wait; echo done
