"""Each recipe's world model over its training seeds, on its task's sealed test file: the horizon error and
the static baseline per seed, their mean and sd, and whether the task's target holds for the mean.

Seed 0 of a recipe is the world model ``roboflow4d reproduce`` trains (its ``world-test`` stage record);
seeds 1 and 2 are ``SEED=S scripts/recipe.sh NAME`` on the same demos (``docs/results/recipes/NAME/seedS/``).
Targets (docs/results/flow_model.md): PushCube at most 1/10 of static and under 1 cm; PickCube and StackCube
at most 1/4 of static.

usage: python scripts/recipe_seeds.py [--out docs/results/recipes/seeds.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from roboflow4d.fileio import provenance, write_json
from roboflow4d.recipes import RECIPES

ROOT = Path(__file__).parents[1]
RESULTS = ROOT / "docs" / "results"
TARGETS = {"PushCube-v1": (1 / 10, 0.01), "PickCube-v1": (1 / 4, None), "StackCube-v1": (1 / 4, None)}
SEEDS = (0, 1, 2)


def record_of(name: str, env: str, seed: int) -> Path:
    if seed == 0:
        return RESULTS / "maniskill" / env / "world-test.json"
    return RESULTS / "recipes" / name / f"seed{seed}" / "eval_test.json"


def test_result(path: Path) -> dict | None:
    """The eval-flow result on the test split in a record (a reproduction stage record or eval-flow's own)."""
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    result = record.get("result", record)
    if result.get("split") != "test":
        raise SystemExit(f"{path} is not a result on the test split")
    return {"horizon_l2": result["horizon_l2"], "static": result["static"]["horizon_l2"],
            "samples": result["samples"], "record": str(path.relative_to(ROOT))}


def recipe_row(name: str) -> dict:
    env = RECIPES[name].env
    seeds = {seed: test_result(record_of(name, env, seed)) for seed in SEEDS}
    done = {s: r for s, r in seeds.items() if r is not None}
    row = {"recipe": name, "env": env, "seeds": {str(s): r for s, r in seeds.items()}}
    if len(done) == len(SEEDS):  # a mean over every training seed, or none
        errors = [r["horizon_l2"] for r in done.values()]
        ratios = [r["horizon_l2"] / r["static"] for r in done.values()]
        row.update(horizon_mean=statistics.fmean(errors), horizon_sd=statistics.stdev(errors),
                   ratio_mean=statistics.fmean(ratios), ratio_sd=statistics.stdev(ratios))
        ratio_target, metres = TARGETS[env]
        row["target_holds"] = row["ratio_mean"] <= ratio_target and (metres is None or row["horizon_mean"] < metres)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=RESULTS / "recipes" / "seeds.json")
    args = parser.parse_args()
    rows = [recipe_row(name) for name in RECIPES]
    print("| recipe | task | test-split horizon error per seed (static) | mean ± sd | ratio, mean ± sd | target |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        cells = ", ".join(f"seed {s}: " + (f"{100 * v['horizon_l2']:.2f} cm ({100 * v['static']:.2f})" if v
                                           else "not yet run") for s, v in r["seeds"].items())
        if "horizon_mean" in r:
            ratio_target, metres = TARGETS[r["env"]]
            target = f"1/{1 / ratio_target:.0f}" + (f", < {100 * metres:.0f} cm" if metres else "")
            print(f"| {r['recipe']} | {r['env']} | {cells} | {100 * r['horizon_mean']:.2f} ± "
                  f"{100 * r['horizon_sd']:.2f} cm | 1/{1 / r['ratio_mean']:.2f} ± {r['ratio_sd']:.3f} | "
                  f"{target}: {'holds' if r['target_holds'] else 'not met'} |")
        else:
            print(f"| {r['recipe']} | {r['env']} | {cells} | - | - | - |")
    write_json(args.out, {"rows": rows, **provenance(["python", *sys.argv])})


if __name__ == "__main__":
    main()
