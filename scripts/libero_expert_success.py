"""Success rate of the scripted LIBERO expert per task, from random initial placements (no rendering).

    python scripts/libero_expert_success.py --suite libero_object --tasks 0 1 2 --seeds 10 --first-seed 100 \
        --out FILE.json

Seed s draws the task's initial placement as ``roboflow4d collect`` does for demo seed s; each seed tries the
grasp variants in turn, as a collection does. The JSON has, per task, the seeds that succeeded, the variant
that did, and the steps taken; a markdown table is printed. With ``--demos DIR`` the successful rollouts of
each task are also written to ``DIR/<task name>_demo.hdf5`` in the official LIBERO schema (states, actions,
proprioception; no images, which ``roboflow4d import-libero`` renders from the states).
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import date
from pathlib import Path

from roboflow4d.data.collect_libero import official_info, rollout_demo
from roboflow4d.data.libero_hdf5 import write_demos
from roboflow4d.envs.libero import LiberoScene, get_task, suite_size
from roboflow4d.envs.libero_expert import GRASP_VARIANTS, run_expert
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import write_json


def task_rate(env_id: str, seeds: range, demos_dir: str | None = None) -> dict:
    scene = LiberoScene(env_id)
    runs, demos = [], []
    start = time.perf_counter()
    try:
        for seed in seeds:
            outcome = {"seed": seed, "variant": None, "steps": None}
            for v, variant in enumerate(GRASP_VARIANTS):
                scene.reset_random(seed)
                rollout = run_expert(scene, max_steps=scene.task.max_steps, config=variant)
                if rollout.succeeded:
                    outcome.update(variant=v, steps=len(rollout.actions))
                    if demos_dir:
                        demos.append(rollout_demo(scene, rollout.actions, rollout.states))
                    break
            runs.append(outcome)
        if demos_dir and demos:
            Path(demos_dir).mkdir(parents=True, exist_ok=True)
            write_demos(Path(demos_dir) / f"{scene.task.name}_demo.hdf5", official_info(scene.task), demos)
    finally:
        scene.close()
    wins = [r for r in runs if r["variant"] is not None]
    return {"env": env_id, "instruction": scene.task.instruction, "successes": len(wins), "tried": len(runs),
            "first_variant": sum(r["variant"] == 0 for r in wins), "runs": runs,
            "seconds": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True)
    parser.add_argument("--tasks", type=int, nargs="*", default=None)
    parser.add_argument("--seeds", type=int, default=10, help="placements per task")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="the first placement seed (the expert was tuned on seeds 0-4, and for LIBERO-Goal and "
                             "LIBERO-10 on 100-109 too; 200 on are untouched)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--demos", default=None, help="folder for the official-schema demo files")
    args = parser.parse_args()
    tasks = args.tasks if args.tasks is not None else list(range(suite_size(args.suite)))
    results = []
    for index in tasks:
        env_id = f"{args.suite}/{index}"
        get_task(env_id)
        try:
            results.append(task_rate(env_id, range(args.first_seed, args.first_seed + args.seeds), args.demos))
        except RoboFlow4DError as err:  # a step the expert has no skill for: the task is in the table, at 0
            results.append({"env": env_id, "instruction": get_task(env_id).instruction, "successes": 0,
                            "tried": args.seeds, "first_variant": 0, "runs": [], "error": str(err), "seconds": 0.0})
        r = results[-1]
        print(f"{env_id}: {r['successes']}/{r['tried']} ({r['seconds']:.0f} s)", flush=True)
        write_json(args.out, {"command": "python scripts/libero_expert_success.py " + " ".join(
            ["--suite", args.suite, "--tasks", *map(str, tasks), "--seeds", str(args.seeds),
             "--first-seed", str(args.first_seed), "--out", args.out]
            + (["--demos", args.demos] if args.demos else [])),
            "date": date.today().isoformat(), "machine": f"{platform.machine()}, {platform.python_version()}",
            "tasks": results})
    print("\n| task | instruction | expert success | first grasp |\n| --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['env']} | {r['instruction']} | {r['successes']}/{r['tried']} | {r['first_variant']} |")


if __name__ == "__main__":
    main()
