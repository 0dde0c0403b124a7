"""How old the plans are that the policies act on in the closed loop, against the oldest plan they trained on.

A policy trains on plans made up to ``--max-plan-age`` steps (8) before the step it acts at; the loop keeps
a plan for a whole atomic task. This reads the episodes of every closed-loop record in a results folder
(their ``plan_steps``) and writes, per record, the share of executed steps that act on an older plan than
training ever showed, and the median and 90th percentile of the plan's age.

usage: python scripts/plan_age.py [--results docs/results/maniskill] [--trained-age 8] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from roboflow4d.evaluate.closed_loop import plan_ages
from roboflow4d.fileio import provenance, write_json


def ages_of(record: dict) -> np.ndarray:
    result = record.get("result", record)  # a reproduction stage record, or an eval results file
    return np.array([a for e in result["episodes"] for a in plan_ages(e)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("docs/results/maniskill"))
    parser.add_argument("--trained-age", type=int, default=8)
    parser.add_argument("--out", type=Path, default=Path("docs/results/maniskill/plan_age.json"))
    args = parser.parse_args(argv)
    rows = {}
    for path in sorted(args.results.glob("*/eval-*.json")):
        record = json.loads(path.read_text())
        if not record.get("settings", {}).get("commands", [[]])[0].count("--planner"):
            continue  # a base policy acts on no plan
        ages = ages_of(record)
        rows[f"{path.parent.name}/{path.stem}"] = {
            "steps": int(len(ages)), "older_than_trained": round(float((ages > args.trained_age).mean()), 3),
            "median": float(np.median(ages)), "p90": float(np.percentile(ages, 90))}
        print(f"{path.parent.name:14s} {path.stem:22s} {rows[path.parent.name + '/' + path.stem]}")
    write_json(args.out, {"trained_age": args.trained_age, "records": rows, **provenance(["python", *sys.argv])})
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
