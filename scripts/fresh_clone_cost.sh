#!/usr/bin/env bash
# What set-up costs: clone this checkout's HEAD into a temporary folder, time `make test` and then `make demo`
# there, and write docs/results/costs.json (commands, wall times, test counts, machine, date).
# usage: bash scripts/fresh_clone_cost.sh [OUT.json]   (run it on a quiet machine: other load slows every step)
set -euo pipefail
out=${1:-docs/results/costs.json}
repo=$(pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
git clone -q "$repo" "$work/roboflow4d"
cd "$work/roboflow4d"
commit=$(git rev-parse --short HEAD)  # the commit tested, whatever the checkout does meanwhile
start=$(date +%s)
make test > "$work/test.log" 2>&1 || {
  mkdir -p "$repo/outputs" && cp "$work/test.log" "$repo/outputs/fresh_clone_test.log"
  tail -30 "$work/test.log"; echo "the whole log: outputs/fresh_clone_test.log"; exit 1; }
test_s=$(( $(date +%s) - start ))
start=$(date +%s)
make demo > "$work/demo.log" 2>&1 || { tail -30 "$work/demo.log"; exit 1; }
demo_s=$(( $(date +%s) - start ))
summary=$(grep -E "^[0-9]+ passed" "$work/test.log" | tail -1)
demo_line=$(grep -iE "succe" "$work/demo.log" | head -1 || true)
cd "$repo"
.venv/bin/python - "$out" "$test_s" "$demo_s" "$summary" "$demo_line" "$commit" <<'PY'
import json, sys
from roboflow4d.fileio import provenance, write_json
out, test_s, demo_s, summary, demo_line, commit = sys.argv[1:]
write_json(out, {"make_test_s": int(test_s), "make_demo_s": int(demo_s), "pytest": summary, "demo": demo_line,
                 "commit": commit, "pip_cache": "filled by an earlier install on this machine",
                 **provenance(["bash", "scripts/fresh_clone_cost.sh", out])})
print(open(out).read())
PY
