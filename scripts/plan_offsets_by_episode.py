"""Where an eval's plans miss their goal, episode by episode: for one atomic task's plans whose oracle
reference holds (``eval --plan-error``), the goal offset's height part per episode (its mean, and its sd
within the episode), its spread across episodes, and the mean offset of the episodes that succeed and of
those that fail. A reading made once per episode (from its first frame) errs the same way in every plan of
the episode; noise from plan to plan would not.

usage: python scripts/plan_offsets_by_episode.py RESULTS.json [--task 1] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from roboflow4d.fileio import provenance, write_json


def by_episode(results: Path, task: int) -> dict:
    episodes = json.loads(results.read_text())["episodes"]
    per, offsets, success = [], [], []
    for e in episodes:
        plans = [p for p in e.get("plan_errors", []) if p["atomic_task"] == task and p.get("grasp_agrees")
                 and "goal_offset" in p]
        if not plans:
            continue
        z = np.array([p["goal_offset"][2] for p in plans])
        per.append({"seed": e["seed"], "success": bool(e["success"]), "plans": len(plans),
                    "height_offset_mean": float(z.mean()), "height_offset_sd": float(z.std())})
        offsets += [p["goal_offset"] for p in plans]
        success += [bool(e["success"])] * len(plans)
    offsets, success = np.array(offsets), np.array(success)
    means = np.array([p["height_offset_mean"] for p in per])
    return {"results": str(results), "atomic_task": task, "episodes": len(per), "plans": len(offsets),
            "height_offset_median_of_episode_means": float(np.median(means)),
            "height_offset_sd_across_episodes": float(means.std()),
            "height_offset_sd_within_episode_median": float(np.median([p["height_offset_sd"] for p in per])),
            "mean_offset_successes": offsets[success].mean(0).round(4).tolist() if success.any() else None,
            "mean_offset_failures": offsets[~success].mean(0).round(4).tolist() if (~success).any() else None,
            "per_episode": per}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path)
    parser.add_argument("--task", type=int, default=1, help="the atomic task (PickCube: 0 reach, 1 carry)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    summary = by_episode(args.results, args.task)
    print({k: v for k, v in summary.items() if k != "per_episode"})
    if args.out:
        write_json(args.out, {**summary, **provenance(["python", *sys.argv])})


if __name__ == "__main__":
    main()
