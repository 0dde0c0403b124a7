#!/usr/bin/env bash
# One named recipe of docs/recipes.md, from demos to its records: bash scripts/recipe.sh push|stack-goal|pick-goal
# Re-run to continue: demos are collected where they stopped, files already made are kept, training resumes.
# DATA (default data/) and RUNS (default runs/recipes/) say where; the records go to docs/results/recipes/NAME/
# (training seed SEED, default 0; another seed trains into NAME-seedS and records into NAME/seedS/).
# Records: eval_val.json on the held-out split (what choices were made on) and eval_test.json on the task's
# sealed test file: 30 demos from seed 30000, which no demo, choice or closed-loop evaluation uses.
set -euo pipefail
name=${1:?usage: scripts/recipe.sh push|stack-goal|pick-goal}
bin=${BIN:-.venv/bin}
data=${DATA:-data}
seed=${SEED:-0}
run=${RUNS:-runs/recipes}/$name
record=docs/results/recipes/$name
if [[ $seed != 0 ]]; then run=$run-seed$seed record=$record/seed$seed; fi
mkdir -p "$record"
rf() { "$bin/roboflow4d" "$@"; }
# the data commands' own reports (counts, wall times) go into the record, beside collect.json
report() { rf "$@" | tee -a "$record/data.log"; }
made() { [[ -e "$1" ]] && echo "kept $1"; }
views=()
case $name in
  push)
    env=PushCube-v1 demos=400 steps=3000 preset=cpu-tiny flows_args=() ;;
  stack-goal)
    env=StackCube-v1 demos=100 steps=3000 preset=stack-goal flows_args=() ;;
  pick-goal)
    env=PickCube-v1 demos=300 steps=3200 preset=pick-goal flows_args=(--query-frame first --first-frame) ;;
  *) echo "unknown recipe $name: choose push, stack-goal or pick-goal" >&2; exit 2 ;;
esac
demo_dir=$data/$env-$demos
flows=$data/${name}_flows.h5
rf collect --env "$env" --num-demos "$demos" --seed 0 --out "$demo_dir"
cp "$demo_dir/collect.json" "$record/collect.json"
made "$flows" || report make-flows --demos "$demo_dir" --out "$flows" "${flows_args[@]}"
if [[ $name == pick-goal ]]; then
  made "$data/${name}_views.h5" || report goal-views --flows "$flows" --demos "$demo_dir" --views 24 --seed 0 \
    --out "$data/${name}_views.h5"
  made "$data/${name}_carry_views.h5" || report goal-views --flows "$flows" --demos "$demo_dir" --views 16 --seed 0 \
    --frame carry --out "$data/${name}_carry_views.h5"
  views=(--goal-views "$data/${name}_views.h5" --start-views "$data/${name}_carry_views.h5")
fi
rf train-flow --flows "$flows" --preset "$preset" --steps "$steps" --batch-size 16 --threads 2 "${views[@]}" \
  --seed "$seed" --out "$run"
cp "$run/train_config.json" "$run/metrics.jsonl" "$record/"
made "$record/eval_val.json" || rf eval-flow --model "$run/model" --flows "$flows" --split val \
  --out "$record/eval_val.json"
test_demos=$data/$env-test test_flows=$data/${name}_test.h5
rf collect --env "$env" --num-demos 30 --seed 30000 --out "$test_demos"
cp "$test_demos/collect.json" "docs/results/recipes/$name/collect_test.json"
made "$test_flows" || report make-flows --demos "$test_demos" --out "$test_flows" "${flows_args[@]}" --test
made "$record/eval_test.json" || rf eval-flow --model "$run/model" --flows "$test_flows" --split test \
  --train-flows "$flows" --out "$record/eval_test.json"
