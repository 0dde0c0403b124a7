"""Print the markdown table of docs/results/policy.md from the run folders of scripts/policy_arms.sh.

usage: python scripts/policy_report.py RUNS_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(runs: Path) -> None:
    print("| policy | flow | held-out MSE (executed 8) | MSE (all 16) | val samples | steps x batch | "
          "training wall time |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for policy in ("dp", "dit"):
        for flow in ("none", "oracle", "model"):
            run = runs / f"{policy}-{flow}"
            if not (run / "eval_val.json").is_file():
                continue
            result = json.loads((run / "eval_val.json").read_text())
            config = json.loads((run / "train_config.json").read_text())
            last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
            train = config["train"]
            print(f"| {policy} | {config['flow']} | {result['mse']:.4f} | {result['mse_full']:.4f} | "
                  f"{result['samples']} | {train['steps']} x {train['batch_size']} | {last['seconds'] / 60:.1f} min |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
