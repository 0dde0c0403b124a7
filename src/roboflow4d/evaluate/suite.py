"""``roboflow4d eval-suite``: every task of a LIBERO suite, closed loop, in the layout of the paper's table.

Before any episode runs, every task is checked: its id, and that the policy and the planner (one folder for
the whole suite, or a pattern with ``{task}``) exist and were trained on its instruction. Each task's
results are an ordinary ``roboflow4d eval`` file (``<out>/task_<i>.json`` with its markdown), so an
interrupted suite resumes task by task and episode by episode; a finished task is read back, not run
again. The suite's record (``<out>/suite.json``) holds every task's per-initial-state successes (what a
paired comparison of two arms needs), the weights' digests, the command, machine, date and the episodes' wall time; the
table (``<out>/suite.md``) has a row per task and the suite's mean success rate, the number the paper
reports per suite.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
from roboflow4d.evaluate.compatibility import (
    MODEL_FILES,
    check_loop_models,
    folder_meta,
    model_folder,
    trained_instructions,
)
from roboflow4d.evaluate.stats import wilson_interval
from roboflow4d.fileio import atomic_path, output_folder, write_json

SUITE_RECORD = "suite.json"


def _for_task(pattern: str | None, index: int) -> str | None:
    return None if pattern is None else pattern.replace("{task}", str(index))


def suite_tasks(suite: str, tasks: list[int] | None) -> list[int]:
    """The task indices to run (all of the suite's by default); a bad suite or index is refused with the valid
    ones."""
    from roboflow4d.envs.libero import SUITES, suite_size

    if suite not in SUITES:
        raise RoboFlow4DError(f"unknown LIBERO suite {suite!r}: choose {', '.join(SUITES)}")
    size = suite_size(suite)
    indices = list(range(size)) if tasks is None else list(tasks)
    bad = [i for i in indices if not 0 <= i < size]
    if bad or not indices:
        raise RoboFlow4DError(f"{suite} has tasks 0..{size - 1}; got --tasks {' '.join(map(str, indices)) or '(none)'}")
    if len(set(indices)) < len(indices):
        raise RoboFlow4DError(f"--tasks names a task twice: {' '.join(map(str, indices))}")
    return indices


def check_suite(suite: str, indices: list[int], policy: str, planner: str | None) -> dict[int, str]:
    """Every task's instruction, after refusing (before any simulator starts) a missing policy or planner
    folder and one trained on other tasks; then each task's own loop checks (the plans' N and K)."""
    from roboflow4d.envs.libero import get_task

    instructions = {i: get_task(f"{suite}/{i}").instruction for i in indices}
    for kind, pattern in (("policy", policy), ("planner", planner)):
        if pattern is None:
            continue
        config_name = MODEL_FILES[kind][0]
        missing = [i for i in indices if not model_folder(_for_task(pattern, i), config_name).joinpath(
            config_name).is_file()]
        if missing:
            raise RoboFlow4DError(f"no {kind} for task {missing[0]} of {suite} ({_for_task(pattern, missing[0])} "
                                  f"holds no {config_name}; {len(missing)} of {len(indices)} tasks lack one): "
                                  f"train it, or leave the task out with --tasks")
        untrained = [i for i in indices if (known := trained_instructions(folder_meta(_for_task(pattern, i), kind)))
                     and instructions[i] not in known]
        if untrained:
            i = untrained[0]
            raise RoboFlow4DError(f"the {kind} {_for_task(pattern, i)} was not trained on {len(untrained)} of the "
                                  f"{len(indices)} tasks of {suite} (e.g. task {i}, {instructions[i]!r}): give one "
                                  f"trained on this suite's demos")
    for i in indices:
        check_loop_models(f"{suite}/{i}", _for_task(policy, i), _for_task(planner, i))
    return instructions


def _task_row(index: int, instruction: str, summary: dict, results: dict) -> dict:
    wins, n = summary["successes"], summary["episodes"]
    return {"task": index, "instruction": instruction, "successes": wins, "episodes": n,
            "success_rate": wins / n, "wilson_95": list(wilson_interval(wins, n)),
            "steps_to_success_mean": summary["steps_to_success_mean"],
            "planner_calls_per_episode": summary["planner_calls_per_episode"],
            "success_by_state": {str(e["seed"]): bool(e["success"]) for e in results["episodes"]},
            "weights_sha256": results["meta"].get("weights_sha256", {}), "results": f"task_{index}.json",
            "seconds": sum(e["seconds"] for e in results["episodes"])}


def suite_markdown(record: dict) -> str:
    """The per-task table of one suite record and its mean success rate."""
    rows = []
    for row in record["tasks"]:
        lo, hi = row["wilson_95"]
        steps = row["steps_to_success_mean"]
        rows.append(f"| {row['task']} | {row['instruction']} | {row['successes']}/{row['episodes']} = "
                    f"{row['success_rate']:.0%} | {lo:.0%}-{hi:.0%} | {'-' if steps is None else f'{steps:.0f}'} | "
                    f"{row['planner_calls_per_episode']:.1f} |")
    wins, total = record["successes"], record["episodes"]
    return "\n".join([
        f"## {record['suite']}: policy {record['policy']}, planner {record['planner'] or 'none'}", "",
        "| task | instruction | success | 95% Wilson | steps to success | plans per episode |",
        "| --- | --- | --- | --- | --- | --- |", *rows, "",
        f"Suite success rate: **{wins}/{total} = {record['success_rate']:.1%}** ({len(record['tasks'])} tasks x "
        f"{record['episodes_per_task']} initial states).", "",
    ])


def evaluate_suite(suite: str, policy: str, planner: str | None, *, tasks: list[int] | None, episodes: int,
                   loop_for: Callable, out_dir: str | Path, compile: bool = False, workers: int = 1,
                   made_by: dict | None = None) -> str:
    """Run (or resume) the suite's tasks; write ``suite.json`` and ``suite.md`` into ``out_dir``; the table."""
    indices = suite_tasks(suite, tasks)
    if episodes < 1:
        raise RoboFlow4DError(f"--episodes must be at least 1, got {episodes}")
    instructions = check_suite(suite, indices, policy, planner)
    out_dir = output_folder(out_dir)
    rows = []
    for index in indices:
        out = out_dir / f"task_{index}.json"
        summary = evaluate_closed_loop(f"{suite}/{index}", _for_task(policy, index), _for_task(planner, index),
                                       episodes=episodes, seed=0, loop=loop_for(f"{suite}/{index}"), out=out,
                                       compile=compile, workers=workers, made_by=made_by)
        rows.append(_task_row(index, instructions[index], summary, json.loads(out.read_text())))
    wins, total = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    record = {"suite": suite, "policy": policy, "planner": planner, "episodes_per_task": episodes,
              "successes": wins, "episodes": total, "success_rate": wins / total,
              "mean_plans_per_episode": sum(r["planner_calls_per_episode"] for r in rows) / len(rows),
              "tasks": rows, "seconds": sum(r["seconds"] for r in rows), **(made_by or {})}
    write_json(out_dir / SUITE_RECORD, record)
    table = suite_markdown(record)
    with atomic_path(out_dir / "suite.md") as tmp:
        tmp.write_text(table)
    return table
