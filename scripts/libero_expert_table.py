"""The scripted LIBERO expert's success table for docs/results/libero.md, from the records of
``scripts/libero_expert_success.py`` (one JSON per suite): per task its rate on the untuned placements, and per
suite how many tasks the expert solves at least 80% of the time.

usage: python scripts/libero_expert_table.py docs/results/libero/expert/*.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

GOOD = 0.8  # a task the expert solves "reliably": its demos can be collected at a reasonable cost


def _link(path: Path) -> str:
    """The record's path as docs/results/libero.md links it."""
    docs = Path(__file__).resolve().parents[1] / "docs" / "results"
    try:
        return str(path.resolve().relative_to(docs))
    except ValueError:
        return str(path)


def main() -> None:
    paths = [Path(p) for p in sys.argv[1:]]
    if not paths:
        raise SystemExit(__doc__)
    print("| suite | task | instruction | expert success | seconds |\n| --- | --- | --- | --- | --- |")
    by_suite: dict[str, tuple[list[dict], list[Path]]] = {}  # a suite's tasks may come in several records
    for path in paths:
        for t in json.loads(path.read_text())["tasks"]:
            suite, index = t["env"].split("/")
            note = f" ({t['error'].split(': ', 1)[1]})" if t.get("error") else ""
            print(f"| {suite} | {index} | {t['instruction']} | {t['successes']}/{t['tried']}{note} | "
                  f"{t['seconds']:.0f} |")
            tasks, files = by_suite.setdefault(suite, ([], []))
            tasks.append(t)
            if path not in files:
                files.append(path)
    print("\n| suite | tasks at >= 80% | all placements | record |\n| --- | --- | --- | --- |")
    for suite, (tasks, files) in by_suite.items():
        good = sum(t["successes"] >= GOOD * t["tried"] for t in tasks)
        wins, tried = sum(t["successes"] for t in tasks), sum(t["tried"] for t in tasks)
        links = ", ".join(f"[{path.name}]({_link(path)})" for path in files)
        print(f"| {suite} | {good} of {len(tasks)} | {wins}/{tried} | {links} |")


if __name__ == "__main__":
    main()
