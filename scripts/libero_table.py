"""The paper's LIBERO table (success %, Spatial / Object / Goal / Long and their mean) from ``eval-suite``
records, with each plan arm paired against its base per suite (same tasks, same initial states: McNemar's
exact test and the difference's 95% interval), beside the paper's numbers.

Records are read from RESULTS/<suite>/<arm>/suite.json, arm one of dp, dp-plans, dit, dit-plans (the base
policy and the same policy with RoboFlow4D plans, a new plan every action chunk), dp-wrist (the base DP seeing
the wrist camera too, paired against dp) and dp-plans-atomic1 / -atomic3 (the plan arm with a plan per atomic
task, its end read at once or after 3 steps of the new gripper sign; paired with each other). The table is
printed; ``--out`` writes it as JSON too.

usage: python scripts/libero_table.py RESULTS [--out docs/results/libero/suite_table.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from roboflow4d.evaluate.stats import paired_comparison, paired_difference_interval
from roboflow4d.fileio import provenance, write_json

SUITES = {"libero_spatial": "Spatial", "libero_object": "Object", "libero_goal": "Goal", "libero_10": "Long"}
ARMS = {"dp": "DP", "dp-plans": "DP + RoboFlow4D", "dit": "DiT", "dit-plans": "DiT + RoboFlow4D",
        "dp-wrist": "DP, wrist camera too", "dp-plans-atomic1": "DP + RoboFlow4D, a plan per atomic task",
        "dp-plans-atomic3": "DP + RoboFlow4D, a plan per atomic task, debounced over 3 steps"}
# (arm, the base it is paired with); the last: what debouncing the atomic-task signal changes
PAIRS = (("dp-plans", "dp"), ("dit-plans", "dit"), ("dp-wrist", "dp"), ("dp-plans-atomic3", "dp-plans-atomic1"))
# the paper's Table 1 (success %, Spatial / Object / Goal / Long / Avg, as printed there)
PAPER = {"dp": (81.6, 91.5, 78.4, 64.0, 78.9), "dp-plans": (89.8, 93.2, 85.2, 72.0, 85.1),
         "dit": (84.2, 96.3, 85.4, 68.8, 83.7), "dit-plans": (90.2, 97.0, 88.4, 75.2, 87.7)}


def _outcomes(record: dict) -> dict[tuple[int, int], bool]:
    """Success per (task, initial state): what two arms are paired on."""
    return {(row["task"], int(state)): ok for row in record["tasks"] for state, ok in row["success_by_state"].items()}


def read_records(results: Path) -> dict[str, dict[str, dict]]:
    found: dict[str, dict[str, dict]] = {}
    for suite in SUITES:
        for arm in ARMS:
            path = results / suite / arm / "suite.json"
            if path.is_file():
                found.setdefault(suite, {})[arm] = {**json.loads(path.read_text()), "path": str(path)}
    return found


def comparisons(records: dict[str, dict[str, dict]]) -> list[dict]:
    """Each arm of PAIRS against its base, per suite, on the (task, initial state) pairs both ran."""
    rows = []
    for suite, arms in records.items():
        for arm, base in PAIRS:
            if arm in arms and base in arms:
                paired = paired_comparison(_outcomes(arms[base]), _outcomes(arms[arm]))
                low, high = paired_difference_interval(paired["only_a"], paired["only_b"], paired["seeds"])
                rows.append({"suite": suite, "arm": arm, "base": base, **paired,
                             "difference": (paired["only_b"] - paired["only_a"]) / max(paired["seeds"], 1),
                             "difference_95": [low, high]})
    return rows


def markdown(records: dict[str, dict[str, dict]], paired: list[dict]) -> str:
    head = "| policy | " + " | ".join(SUITES.values()) + " | Avg |"
    lines = [head, "| --- " * (len(SUITES) + 2) + "|"]
    for arm, label in ARMS.items():
        cells = []
        for suite in SUITES:
            r = records.get(suite, {}).get(arm)
            cells.append("-" if r is None else f"{100 * r['success_rate']:.1f} ({r['successes']}/{r['episodes']})")
        rates = [records[s][arm]["success_rate"] for s in SUITES if arm in records.get(s, {})]
        avg = f"{100 * sum(rates) / len(rates):.1f}" if len(rates) == len(SUITES) else "-"
        if any(c != "-" for c in cells):
            lines.append(f"| {label} (measured) | " + " | ".join(cells) + f" | {avg} |")
    for arm, label in ((a, ARMS[a]) for a in PAPER):
        lines.append(f"| {label} (paper) | " + " | ".join(f"{v:.1f}" for v in PAPER[arm]) + " |")
    lines += ["", "| suite | arm against its base | pairs | only base | only the arm | difference (95%) | "
                  "McNemar p |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in paired:
        low, high = row["difference_95"]
        lines.append(f"| {SUITES[row['suite']]} | {ARMS[row['arm']]} vs {ARMS[row['base']]} | {row['seeds']} | "
                     f"{row['only_a']} | {row['only_b']} | {100 * row['difference']:+.1f} "
                     f"({100 * low:+.1f} to {100 * high:+.1f}) | {row['p_value']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="folder of <suite>/<arm>/suite.json records")
    parser.add_argument("--out", type=Path, default=None, help="the table as JSON")
    args = parser.parse_args(argv)
    records = read_records(args.results)
    if not records:
        raise SystemExit(f"no <suite>/<arm>/suite.json under {args.results}: run roboflow4d eval-suite --out "
                         f"{args.results}/SUITE/ARM first")
    paired = comparisons(records)
    print(markdown(records, paired))
    if args.out:
        arms = {suite: {arm: {k: r[k] for k in ("success_rate", "successes", "episodes", "path")}
                        for arm, r in found.items()} for suite, found in records.items()}
        command = ["python", "scripts/libero_table.py", *(sys.argv[1:] if argv is None else argv)]
        write_json(args.out, {"arms": arms, "paired": paired, "paper": PAPER, **provenance(command)})


if __name__ == "__main__":
    main()
