#!/usr/bin/env bash
# Reduced ablation (issue #5 item 4): train the three arms written by make_ablation_configs.py, all
# three at once on this 2-core machine (1 torch thread each; the budget is a step count, so sharing
# the cores changes the wall time, not the training), then score the exports.
#   bash benchmarks/run_ablation.sh            # from the repository root
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
A=ufm_coreg/configs/experiments/ablation
mkdir -p runs/ablation
train() { "$PY" -m ufm_coreg train --config "$1" --threads 1 --progress none --json > "runs/ablation/$(basename "$1" .yaml).json"; }
( for s in 1 2 3; do train $A/full-stage$s.yaml; done ) &
( for s in 1 2 3; do train $A/no-assistant-stage$s.yaml; done ) &
train $A/no-staged.yaml &
wait
for arm in full/stage3 no-assistant/stage3 no-staged/all; do
  "$PY" -m ufm_coreg evaluate --set all --matchers ufm --weights "runs/ablation/$arm.pt" --limit 10 \
      --out "runs/ablation/eval-${arm%%/*}" --no-plots > "runs/ablation/eval-${arm%%/*}.md"
done
