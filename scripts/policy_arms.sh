#!/usr/bin/env bash
# Train and evaluate the six PushCube policy arms of docs/results/policy.md: dp and dit, each with no flow,
# the oracle flow and the plans of a frozen RoboFlow4D. Resumable: re-run it and finished runs are kept.
#
# usage: scripts/policy_arms.sh DEMOS FLOWS WORLD_MODEL OUT [STEPS] [THREADS]
#        POLICIES="dp" scripts/policy_arms.sh ...   # one denoiser only (e.g. to run two in parallel)
set -euo pipefail
demos=$1 flows=$2 world=$3 out=$4 steps=${5:-2000} threads=${6:-1}
bin=${BIN:-.venv/bin}
for policy in ${POLICIES:-dp dit}; do
  for flow in none oracle "model:$world"; do
    name=$policy-${flow%%:*}
    if [[ ! -f $out/$name/eval_val.json ]]; then
      "$bin/roboflow4d" train-policy --demos "$demos" --flows "$flows" --policy "$policy" --flow "$flow" \
        --out "$out/$name" --steps "$steps" --batch-size 64 --threads "$threads"
      "$bin/roboflow4d" eval-policy --run "$out/$name" --out "$out/$name/eval_val.json"
    fi
  done
done
