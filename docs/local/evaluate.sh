#!/usr/bin/env bash
# The evaluation of docs/local_policy.md: the shipped `local` policy beside the goal policy
# (and, in the paper's settings, the shipped MADDPG policy), unshielded (method none) and
# under MAMPS with the planned backup. Writes docs/local/*.json. Usage, from the repository
# root: bash docs/local/evaluate.sh [paper|baselines|scale|all]
# (MAMPS=".venv/bin/mamps" by default).
set -euo pipefail
MAMPS=${MAMPS:-.venv/bin/mamps}
OUT=docs/local
part=${1:-all}
settings="4a4o 3a3o 3a4o 4a3o"
if [[ $part == paper || $part == all ]]; then  # the local policy, 500 episodes
  for s in $settings; do
    $MAMPS evaluate --agents "${s:0:1}" --obstacles "${s:2:1}" --policy local \
      --methods none,mamps --episodes 500 --backup planned --json "$OUT/local_${s}.json" --force
  done
fi
if [[ $part == baselines || $part == all ]]; then  # goal and MADDPG, 100 episodes
  for s in $settings; do
    for policy in goal maddpg; do
      $MAMPS evaluate --agents "${s:0:1}" --obstacles "${s:2:1}" --policy $policy \
        --methods none,mamps --episodes 100 --backup planned \
        --json "$OUT/${policy}_${s}_e100.json" --force
    done
  done
fi
if [[ $part == scale || $part == all ]]; then
  # N cars and N obstacles at the 4A4O density (w = sqrt(N)/2), episodes of 300 w steps; the
  # goal policy's rows are docs/scale/goal_nN_planned.json (the same command, --policy goal).
  for spec in "64 4.0 1200 8 none,mamps" "256 8.0 2400 1 none,mamps" "1024 16.0 4800 1 mamps"; do
    read -r n w steps episodes methods <<<"$spec"
    suffix=$([[ $n == 64 ]] && echo "" || echo _e1)
    $MAMPS evaluate --agents "$n" --obstacles "$n" --arena-half-width "$w" \
      --episode-steps "$steps" --policy local --methods "$methods" --episodes "$episodes" \
      --backup planned --json "$OUT/local_n${n}${suffix}.json" --force
  done
  # the goal policy on the local policy's one start state at 256 and 1,024 (paired rows)
  for spec in "256 8.0 2400" "1024 16.0 4800"; do
    read -r n w steps <<<"$spec"
    $MAMPS evaluate --agents "$n" --obstacles "$n" --arena-half-width "$w" --episode-steps "$steps" \
      --policy goal --methods mamps --episodes 1 --backup planned \
      --json "$OUT/goal_n${n}_e1.json" --force
  done
fi
