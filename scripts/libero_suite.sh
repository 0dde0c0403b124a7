#!/usr/bin/env bash
# One LIBERO suite, the paper's way, from scripted demos to its eval-suite records:
#   bash scripts/libero_suite.sh libero_object|libero_spatial|libero_goal|libero_10
# One multi-task, language-conditioned Diffusion Policy on every task's demos, trained twice (the base, and
# with the flow file's plans), and one world model for the suite; both arms evaluated on each task's 50
# initial states by `roboflow4d eval-suite`. Re-run to continue: demos are collected where they stopped,
# files made are kept, trainings and evaluations resume. The trained models are shipped as
# checkpoints/SUITE-{world,dp,dp-plans} (with their training configs and logs) and evaluated from there, so
# that the evaluations, hours long on a CPU, resume on any machine from the records they have written.
# DEMOS per task (default 20; LIBERO's own datasets hold 50), STEPS per training (default 3000), EPISODES per
# task (default 50: all its initial states), TASKS (default all of the suite's), WORKERS (collect and
# evaluation processes, default 2); DATA, RUNS, CHECKPOINTS and RECORDS (default data/, runs/libero/,
# checkpoints/ and docs/results/libero/suites/) say where; the records go to RECORDS/SUITE/ARM/, each task's
# collect record (the seeds kept, those the expert failed) to RECORDS/SUITE/collect/.
# COLLECT_ONLY=1 stops after the demos (LIBERO-10: TASKS="0 2 4 5 6 7 8", the tasks the expert solves).
# PRESET=paper gives the paper's sizes (for a GPU, with DEMOS=50). WRIST=1 collects the wrist camera too and
# adds the arm dp-wrist: the base policy seeing the wrist camera beside the agentview. The plan arm gets a new
# plan every action chunk, the rule of the ManiSkill table (docs/decisions.md: a plan per atomic task leaves the
# policy acting on plans older than any it was trained on). REPLAN=atomic adds the arm dp-plans-atomicD, the
# paper's rule: a new plan when the atomic task ends, read from the executed gripper command once its new sign
# has held for DEBOUNCE steps (default 3, as make-flows cuts its segments; 1: at once).
set -euo pipefail
suite=${1:?usage: scripts/libero_suite.sh libero_object|libero_spatial|libero_goal|libero_10}
bin=${BIN:-.venv/bin}
demos=${DEMOS:-20} steps=${STEPS:-3000} workers=${WORKERS:-2} preset=${PRESET:-cpu-tiny}
data=${DATA:-data}/$suite run=${RUNS:-runs/libero}/$suite records=${RECORDS:-docs/results/libero/suites}
record=$records/$suite
episodes=${EPISODES:-50} wrist=${WRIST:-0} replan=${REPLAN:-chunk} debounce=${DEBOUNCE:-3}
tasks=${TASKS:-$("$bin/python" -c "from roboflow4d.envs.libero import suite_size; print(*range(suite_size('$suite')))")}
rf() { "$bin/roboflow4d" "$@"; }
made() { [[ -e "$1" ]] && echo "kept $1"; }
text=(--set text_max_length=96)  # every LIBERO instruction read whole (the longest is 88 bytes)
arms=(world dp dp-plans)
[[ $wrist == 1 ]] && arms+=(dp-wrist)
ckpt=${CHECKPOINTS:-checkpoints}/$suite  # the trained models, shipped: evaluations resume from them anywhere
shipped() { for name in "${arms[@]}"; do [[ -f $ckpt-$name/train_config.json ]] || return 1; done; }
ship() {  # a finished run's model, with its training config and log, as checkpoints/SUITE-NAME
  mkdir -p "$(dirname "$ckpt")" && rm -rf "$ckpt-$1.tmp" && cp -r "$run/$1/model" "$ckpt-$1.tmp"
  cp "$run/$1/train_config.json" "$run/$1/metrics.jsonl" "$ckpt-$1.tmp/" && mv "$ckpt-$1.tmp" "$ckpt-$1"
}
if ! shipped; then
  folders=() wrist_flag=()
  [[ $wrist == 1 ]] && wrist_flag=(--wrist)
  for t in $tasks; do
    rf collect --env "$suite/$t" --num-demos "$demos" --seed 0 --workers "$workers" --out "$data/task_$t" \
      "${wrist_flag[@]}"
    mkdir -p "$record/collect" && cp "$data/task_$t/collect.json" "$record/collect/task_$t.json"  # seeds kept, failed
    folders+=("$data/task_$t")
  done
  if [[ ${COLLECT_ONLY:-0} == 1 ]]; then echo "demos in $data (COLLECT_ONLY=1: nothing trained)"; exit 0; fi
  mkdir -p "$record"
  made "$data/flows.h5" || rf make-flows --demos "${folders[@]}" --out "$data/flows.h5" --query-frame first \
    | tee "$record/make_flows.log"
  rf train-flow --flows "$data/flows.h5" --preset "$preset" --steps "$steps" "${text[@]}" --out "$run/world"
  policy=(--demos "${folders[@]}" --flows "$data/flows.h5" --policy dp --preset "$preset" --steps "$steps"
          --set pred_horizon=20 --set use_language=true "${text[@]}")
  rf train-policy "${policy[@]}" --flow none --out "$run/dp"
  rf train-policy "${policy[@]}" --flow oracle --out "$run/dp-plans"
  [[ $wrist == 1 ]] && rf train-policy "${policy[@]}" --flow none --set wrist_camera=true --out "$run/dp-wrist"
  for name in "${arms[@]}"; do [[ -d $ckpt-$name ]] || ship "$name"; done
fi
# one arm on every task's initial states: evaluate ARM [eval-suite options]
# shellcheck disable=SC2086  # the task list is words
evaluate() { local arm=$1; shift; rf eval-suite --suite "$suite" --tasks $tasks --episodes "$episodes" \
  --workers "$workers" --out "$record/$arm" "$@"; }
plans=(--policy "$ckpt-dp-plans" --planner "$ckpt-world")
evaluate dp --policy "$ckpt-dp"
evaluate dp-plans "${plans[@]}" --replan every --replan-every 1 --replan-unit chunk
if [[ $replan == atomic ]]; then
  evaluate "dp-plans-atomic$debounce" "${plans[@]}" --replan atomic --gripper-debounce "$debounce"
fi
if [[ $wrist == 1 ]]; then
  evaluate dp-wrist --policy "$ckpt-dp-wrist"
fi
"$bin/python" scripts/libero_table.py "$records" --out "$records/table.json"
