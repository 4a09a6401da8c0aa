#!/usr/bin/env bash
# The robust-MAMPS experiment (docs/robust.md): its three tables come from the JSON rows this
# script writes into docs/robust/, summarised by docs/robust/summarise.py.
# Run from the repository root: `bash docs/robust/run.sh` (about 30 min on 2 cores).
set -euo pipefail
out=docs/robust
mamps=${MAMPS:-.venv/bin/mamps}
episodes=${EPISODES:-200}

# One evaluation into one JSON file; a file already there is kept (the script resumes),
# unless FORCE=1.
run() {
  local json=$1; shift
  if [ -f "$json" ] && [ "${FORCE:-0}" != 1 ]; then echo "kept $json"; return; fi
  $mamps evaluate "$@" --episodes "$episodes" --methods mamps --force --json "$json"
}

# 1. Zero contacts under the robust shield, and contacts under the nominal one (D2 = 0):
#    4A4O and 6A4O, adversarial / random / NaN policies, D = 0.05, adversarial slips.
for setting in "4 4" "6 4"; do
  set -- $setting
  for policy in adversarial random nan; do
    for d2 in 0.05 0; do
      for backup in brake swerve committed; do
        run "$out/guarantee_${1}a${2}o_${policy}_${backup}_d2_${d2}.json" \
          --agents "$1" --obstacles "$2" --policy "$policy" --backup "$backup" \
          --disturbance 0.05 --disturbance-mode adversarial --shield-disturbance "$d2"
      done
    done
  done
done

# 2. The price of robustness: the shield-trained 4A4O policy under MAMPS, D in
#    {0, 0.01, 0.02, 0.05, 0.1}, the three backups, both slip modes (D2 = D).
for d in 0 0.01 0.02 0.05 0.1; do
  for backup in swerve committed brake; do
    for mode in adversarial random; do
      if [ "$d" = 0 ] && [ "$mode" = random ]; then continue; fi  # D = 0: no slips to draw
      run "$out/price_${backup}_${mode}_d_${d}.json" --agents 4 --obstacles 4 \
        --policy maddpg-shielded --backup "$backup" --disturbance "$d" --disturbance-mode "$mode"
    done
  done
done
# 3. A policy trained under the committed backup's shield in a slipping world
#    (`mamps train --agents 4 --obstacles 4 --shield mamps --backup committed --disturbance 0.01
#    --steps 120000 --seed S`, the best checkpoint kept in docs/robust/4a4o_committed_d01/)
#    under MAMPS with that backup, D2 = D.
#    TRAINED_D="0 0.01" (say) runs only those D, so that two processes can share the block.
if [ -d "$out/4a4o_committed_d01" ]; then
  for d in ${TRAINED_D:-0 0.01 0.02 0.05 0.1}; do
    for mode in adversarial random; do
      if [ "$d" = 0 ] && [ "$mode" = random ]; then continue; fi
      run "$out/trained_robust_${mode}_d_${d}.json" --policy "$out/4a4o_committed_d01" \
        --disturbance "$d" --disturbance-mode "$mode"
    done
  done
fi
echo done
