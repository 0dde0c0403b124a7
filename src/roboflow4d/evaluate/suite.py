"""``roboflow4d eval-suite``: every task of a LIBERO suite, closed loop, in the layout of the paper's table.

Each task's results are an ordinary ``roboflow4d eval`` file (``<out>/task_<i>.json`` with its markdown),
so an interrupted suite resumes task by task and episode by episode. The table (``<out>/suite.md``) has a
row per task (success, Wilson interval, steps) and the suite's mean success rate, the number the paper
reports per suite.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
from roboflow4d.evaluate.stats import wilson_interval
from roboflow4d.fileio import atomic_path, output_folder


def _for_task(pattern: str | None, index: int) -> str | None:
    return None if pattern is None else pattern.replace("{task}", str(index))


def evaluate_suite(suite: str, policy: str, planner: str | None, *, tasks: list[int] | None, episodes: int,
                   loop_for: Callable, out_dir: str | Path, compile: bool = False) -> str:
    from roboflow4d.envs.libero import get_task, parse_env_id, suite_size

    parse_env_id(f"{suite}/0")
    out_dir = Path(out_dir)
    output_folder(out_dir)
    indices = list(range(suite_size(suite))) if tasks is None else tasks
    rows, total_wins, total = [], 0, 0
    for index in indices:
        env_id = f"{suite}/{index}"
        summary = evaluate_closed_loop(env_id, _for_task(policy, index), _for_task(planner, index),
                                       episodes=episodes, seed=0, loop=loop_for(env_id),
                                       out=out_dir / f"task_{index}.json", compile=compile)
        wins, n = summary["successes"], summary["episodes"]
        lo, hi = wilson_interval(wins, n)
        steps = summary["steps_to_success_mean"]
        rows.append(f"| {index} | {get_task(env_id).instruction} | {wins}/{n} = {wins / n:.0%} | "
                    f"{lo:.0%}-{hi:.0%} | {'-' if steps is None else f'{steps:.0f}'} |")
        total_wins, total = total_wins + wins, total + n
    table = "\n".join([
        f"## {suite}: policy {policy}, planner {planner or 'none'}", "",
        "| task | instruction | success | 95% Wilson | steps to success |", "| --- | --- | --- | --- | --- |",
        *rows, "",
        f"Suite success rate: **{total_wins}/{total} = {total_wins / max(total, 1):.1%}** "
        f"({len(indices)} tasks x {episodes} initial states).", "",
    ])
    with atomic_path(out_dir / "suite.md") as tmp:
        tmp.write_text(table)
    return table
