#!/usr/bin/env bash
# One named recipe of docs/recipes.md, from demos to its records: bash scripts/recipe.sh push|stack-goal|pick-goal
# Re-run to continue: demos are collected where they stopped, files already made are kept, training resumes.
# DATA (default data/) and RUNS (default runs/recipes/) say where; the records go to docs/results/recipes/NAME/
# (training seed SEED, default 0; another seed trains into NAME-seedS and records into NAME/seedS/); WORKERS
# collect processes (default 1); THREADS for training (default 2; it changes the speed, the weights only by float
# rounding: two trainings side by side on two cores run best with THREADS=1 each).
# Records: eval_val.json on the held-out split (what choices were made on) and eval_test.json on the task's
# sealed test file: 30 demos from seed 30000, which no demo, choice or closed-loop evaluation uses.
set -euo pipefail
name=${1:?usage: scripts/recipe.sh push|stack-goal|pick-goal}
bin=${BIN:-.venv/bin}
data=${DATA:-data}
seed=${SEED:-0}
workers=${WORKERS:-1}  # collect processes (the same demos whatever the count)
threads=${THREADS:-2}
run=${RUNS:-runs/recipes}/$name
record=docs/results/recipes/$name
if [[ $seed != 0 ]]; then run=$run-seed$seed record=$record/seed$seed; fi
mkdir -p "$record"
rf() { "$bin/roboflow4d" "$@"; }
# the data commands' own reports (counts, wall times) go into the record, beside collect.json
report() { rf "$@" | tee -a "$record/data.log"; }
made() { [[ -e "$1" ]] && echo "kept $1"; }
# the recipe's settings, written once in src/roboflow4d/recipes.py: env, demos, steps, preset, batch,
# flows_args=(...) and goal_views=(VIEWS:FRAME ...)
settings=$("$bin/python" -m roboflow4d.recipes "$name") || exit 2
eval "$settings"
views=()
demo_dir=$data/$env-$demos
flows=$data/${name}_flows.h5
rf collect --env "$env" --num-demos "$demos" --seed 0 --workers "$workers" --out "$demo_dir"
cp "$demo_dir/collect.json" "$record/collect.json"
made "$flows" || report make-flows --demos "$demo_dir" --out "$flows" "${flows_args[@]}"
for spec in "${goal_views[@]}"; do  # VIEWS:FRAME, e.g. 24:first
  count=${spec%%:*} frame=${spec#*:}
  file=$data/${name}_views.h5 option=--goal-views
  if [[ $frame == carry ]]; then file=$data/${name}_carry_views.h5 option=--start-views; fi
  made "$file" || report goal-views --flows "$flows" --demos "$demo_dir" --views "$count" --seed 0 \
    --frame "$frame" --out "$file"
  views+=("$option" "$file")
done
rf train-flow --flows "$flows" --preset "$preset" --steps "$steps" --batch-size "$batch" --threads "$threads" "${views[@]}" \
  --seed "$seed" --out "$run"
cp "$run/train_config.json" "$run/metrics.jsonl" "$record/"
made "$record/eval_val.json" || rf eval-flow --model "$run/model" --flows "$flows" --split val \
  --out "$record/eval_val.json"
test_demos=$data/$env-test test_flows=$data/${name}_test.h5
rf collect --env "$env" --num-demos 30 --seed 30000 --workers "$workers" --out "$test_demos"
cp "$test_demos/collect.json" "docs/results/recipes/$name/collect_test.json"
made "$test_flows" || report make-flows --demos "$test_demos" --out "$test_flows" "${flows_args[@]}" --test
made "$record/eval_test.json" || rf eval-flow --model "$run/model" --flows "$test_flows" --split test \
  --train-flows "$flows" --out "$record/eval_test.json"
