#!/usr/bin/env bash
# The evaluation of docs/local_policy.md: the shipped `local` policy beside the goal policy
# (and, in the paper's settings, the shipped MADDPG policies), unshielded (method none) and
# under MAMPS with the planned backup. Writes docs/local/*.json. Usage, from the repository
# root: bash docs/local/evaluate.sh [paper|scale|all] (MAMPS=".venv/bin/mamps" by default).
set -euo pipefail
MAMPS=${MAMPS:-.venv/bin/mamps}
OUT=docs/local
part=${1:-all}
if [[ $part == paper || $part == all ]]; then
  for s in 3a3o 3a4o 4a3o 4a4o; do
    n=${s:0:1}; m=${s:2:1}
    for policy in local goal maddpg; do
      $MAMPS evaluate --agents "$n" --obstacles "$m" --policy $policy --methods none,mamps \
        --episodes 500 --backup planned --json "$OUT/${policy}_${s}.json" --force
    done
  done
fi
if [[ $part == scale || $part == all ]]; then
  # N cars and N obstacles at the 4A4O density (w = sqrt(N)/2), episodes of 300 w steps, the
  # episode counts (and so the start states) of docs/scale/goal_nN_planned.json.
  for spec in "64 4.0 1200 8" "256 8.0 2400 4" "1024 16.0 4800 2"; do
    read -r n w steps episodes <<<"$spec"
    $MAMPS evaluate --agents "$n" --obstacles "$n" --arena-half-width "$w" \
      --episode-steps "$steps" --policy local --methods none,mamps --episodes "$episodes" \
      --backup planned --json "$OUT/local_n${n}.json" --force
  done
fi
