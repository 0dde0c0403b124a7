"""Closed-loop evaluations side by side, each paired with a reference on the same seeds (McNemar).

Each ARM is NAME=RESULTS, an ``eval`` results file or a reproduction stage record of one; the first is the
reference the others are paired against. Writes the eval files' own ``meta`` and ``made_by`` beside the
comparison, so the record says what ran, and copies nothing else.

usage: python scripts/compare_evals.py --out FILE.json NAME=RESULTS [NAME=RESULTS ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from roboflow4d.evaluate.closed_loop import plan_ages
from roboflow4d.evaluate.stats import paired_comparison, wilson_interval
from roboflow4d.fileio import provenance, write_json


def _read(path: Path) -> tuple[dict, dict | None]:
    """The eval result in a file (a reproduction stage record, or an eval results file) and who made it."""
    record = json.loads(path.read_text())
    return record.get("result", record), record.get("made_by")


def summary(result: dict) -> dict:
    wins = {e["seed"]: bool(e["success"]) for e in result["episodes"]}
    k, n = sum(wins.values()), len(wins)
    ages = [a for e in result["episodes"] for a in plan_ages(e)]
    return {"successes": k, "episodes": n, "seeds": [min(wins), max(wins)],
            "succeeded": sorted(seed for seed, won in wins.items() if won),
            "wilson": [round(x, 3) for x in wilson_interval(k, n)],
            "plans_per_episode": result["summary"].get("planner_calls_per_episode"),
            "median_plan_age": sorted(ages)[len(ages) // 2] if ages else None,
            "milestones": result["summary"].get("milestones"),
            "plan_error": result["summary"].get("plan_error"),  # eval --plan-error: per atomic task, all and matched
            "seconds": round(sum(e.get("seconds", 0.0) for e in result["episodes"]), 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("arms", nargs="+", metavar="NAME=RESULTS")
    args = parser.parse_args(argv)
    arms = dict(arm.split("=", 1) for arm in args.arms)
    read = {name: _read(Path(path)) for name, path in arms.items()}
    results = {name: result for name, (result, _) in read.items()}
    reference = next(iter(results))
    ref_wins = {e["seed"]: bool(e["success"]) for e in results[reference]["episodes"]}
    rows = {}
    for name, result in results.items():
        row = {"file": arms[name], **summary(result), "meta": result.get("meta"), "made_by": read[name][1]}
        if name != reference:
            row["vs_" + reference] = paired_comparison(ref_wins, {e["seed"]: bool(e["success"])
                                                                  for e in result["episodes"]})
        rows[name] = row
        paired = row.get("vs_" + reference)
        print(f"{name:28s} {row['successes']:3d}/{row['episodes']}  plans/ep {row['plans_per_episode']}"
              + (f"  +{paired['only_b']}/-{paired['only_a']} p={paired['p_value']:.3f}" if paired else ""))
    write_json(args.out, {"reference": reference, "arms": rows, **provenance(["python", *sys.argv])})
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
