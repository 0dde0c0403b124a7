"""Check that a recipe trains exactly as a command recorded by an earlier version of roboflow4d did.

``train`` trains a few steps, logging every one, with whatever roboflow4d is importable (run it once in a
checkout of the earlier version, ``PYTHONPATH=OLD/src``, with ``--from-record``: the model options of a
recorded ``train_config.json``, applied to cpu-tiny as ``--set`` options; and once here with ``--preset``).
``compare`` then checks the two runs' logged losses step by step and their weights, EMA and optimizer state
tensor by tensor, and writes a JSON record.

usage: python scripts/recipe_parity.py train (--preset NAME | --from-record TRAIN_CONFIG.json) --flows F.h5
           [--goal-views V.h5] [--start-views C.h5] [--steps 50] --out RUN
       python scripts/recipe_parity.py compare RUN_BEFORE RUN_AFTER --out RECORD.json
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import shutil
from pathlib import Path

import torch

DATA_FIELDS = ("num_points", "num_keyframes", "history", "history_first_frame", "teacher_dim")


def recorded_options(saved: dict, base: dict, prefix: str = "") -> list[str]:
    """``--set`` options that turn the config ``base`` into ``saved`` (both as dicts), the data's fields aside."""
    options = []
    for key, value in saved.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            options += recorded_options(value, base[key], f"{prefix}{key}.")
        elif key not in DATA_FIELDS and base.get(key) != value and not (
                isinstance(value, list) and tuple(value) == base.get(key)):
            options.append(f"{prefix}{key}={json.dumps(value)}")
    return options


def train(args: argparse.Namespace) -> None:
    from roboflow4d.config import override
    from roboflow4d.model.config import preset
    from roboflow4d.model.train import train_flow
    from roboflow4d.training import TrainConfig

    torch.set_num_threads(args.threads)
    if args.from_record:
        saved = json.loads(Path(args.from_record).read_text())["model"]
        options = recorded_options(saved, dataclasses.asdict(preset("cpu-tiny")))
        print("--set", " --set ".join(options))
        model_config = override(preset("cpu-tiny"), options)
    else:
        model_config = preset(args.preset)
    shutil.rmtree(args.out, ignore_errors=True)
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=1e-3, seed=args.seed, log_every=1)
    train_flow(args.flows, args.out, model_config, config, goal_views=args.goal_views, start_views=args.start_views,
               progress=False)


def compare(args: argparse.Namespace) -> None:
    from safetensors.torch import load_file

    from roboflow4d.fileio import write_json
    from roboflow4d.model.migrations import rename_v1_weights

    runs = [Path(args.before), Path(args.after)]
    logs = [[json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()] for run in runs]
    untimed = [[{k: v for k, v in entry.items() if k != "seconds"} for entry in log] for log in logs]
    tensors = {}
    for name in ("model/model.safetensors", "checkpoint/model.safetensors", "checkpoint/ema.safetensors",
                 "checkpoint/optimizer.safetensors"):
        before, after = (load_file(str(run / name)) for run in runs)
        if "optimizer" not in name:
            before = rename_v1_weights(before)  # the earlier version's names, where they differ
        tensors[name] = set(before) == set(after) and all(torch.equal(before[k], after[k]) for k in before)
    record = {"before": str(runs[0]), "after": str(runs[1]), "steps": len(logs[0]),
              "losses_equal_every_step": untimed[0] == untimed[1], "tensors_identical": tensors,
              "losses": sorted(k for k in logs[0][0] if k not in ("step", "lr", "grad_norm", "seconds")),
              "total_at_last_step": logs[0][-1]["total"], "command": args.command,
              "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads",
              "date": datetime.date.today().isoformat()}
    write_json(args.out, record)
    print(json.dumps(record, indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(required=True)
    p = sub.add_parser("train")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--preset")
    source.add_argument("--from-record", type=Path)
    p.add_argument("--flows", required=True, type=Path)
    p.add_argument("--goal-views", type=Path)
    p.add_argument("--start-views", type=Path)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", required=True, type=Path)
    p.set_defaults(func=train)
    p = sub.add_parser("compare")
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--command", default="", help="the commands that made the two runs, for the record")
    p.add_argument("--out", required=True, type=Path)
    p.set_defaults(func=compare)
    args = parser.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
