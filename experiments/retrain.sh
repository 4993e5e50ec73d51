#!/usr/bin/env bash
# Retrain the default weights with the packaged recipe (ufm_coreg/configs/stage{1,2,3}.yaml: structure
# input, data.holdout: scene-disjoint) and score the export on the scene-disjoint validation set next
# to the shipped weights and the classical matchers. Every stage resumes from its checkpoint when the
# script is run again.
#   bash experiments/retrain.sh              # budgets of the configs (40 + 25 + 35 min on 2 cores)
#   SCALE=4 DEVICE=cuda bash experiments/retrain.sh   # 4x the budgets, on a GPU
#   BUDGET=steps THREADS=1 bash experiments/retrain.sh  # the shipped weights' step counts (3,540 / 2,042 /
#                                                       # 3,068) instead of minutes: a loaded machine
#                                                       # takes longer, the schedule stays the same
# Outputs: runs/scene/stage{1,2,3}.pt and their logs, runs/scene/eval/{new,shipped}/results.md.
# Registering the new weights as the default (only when they beat the shipped ones on this split and
# on the product benchmark) is a separate step:
#   cp runs/scene/stage3.pt ufm_coreg/weights/ufm-tiny-default.pt && ufm-coreg weights register ufm_coreg/weights/ufm-tiny-default.pt
set -euo pipefail
cd "$(dirname "$0")/.."
UFM=${UFM:-.venv/bin/ufm-coreg}
SCALE=${SCALE:-1}
DEVICE=${DEVICE:-auto}
BUDGET=${BUDGET:-minutes}
THREADS=${THREADS:-2}
minutes() { python3 -c "print($1 * $SCALE)"; }
budget() {  # budget MINUTES STEPS
    if [ "$BUDGET" = steps ]; then echo --max-minutes 1000 --max-steps "$2"; else echo --max-minutes "$(minutes "$1")"; fi
}
# shellcheck disable=SC2046
"$UFM" train --stage 1 --config stage1 --threads "$THREADS" --device "$DEVICE" $(budget 40 3540)
# shellcheck disable=SC2046
"$UFM" train --stage 2 --config stage2 --threads "$THREADS" --device "$DEVICE" $(budget 25 2042)
# shellcheck disable=SC2046
"$UFM" train --stage 3 --config stage3 --threads "$THREADS" --device "$DEVICE" $(budget 35 3068)
"$UFM" evaluate --set scene-disjoint --matchers ufm --weights runs/scene/stage3.pt --device "$DEVICE" \
    --out runs/scene/eval/new
"$UFM" evaluate --set scene-disjoint --matchers ufm,sift,structural,classical --device "$DEVICE" \
    --out runs/scene/eval/shipped
