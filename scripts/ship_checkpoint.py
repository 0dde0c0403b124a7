"""Copy a trained model out of a reproduction's work folder into checkpoints/NAME, ready to ship.

The weights and config are copied as they are; the JSON records beside them (the training config, the
evaluations) are copied with the work folder's path written as ``WORK``, as the reproduction's records write
it, so that no file names a path of the machine that trained it. A world model's run folder holds
``model/{config.json,model.safetensors}``, a policy's ``model/{policy_config.json,policy.safetensors}``.

usage: python scripts/ship_checkpoint.py RUN NAME [--work runs/reproduce] [--record NAME=FILE.json ...]
  e.g. python scripts/ship_checkpoint.py runs/reproduce/PushCube-v1/world pushcube-push \
           --record eval_test.json=runs/reproduce/PushCube-v1/world-test.json
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from roboflow4d.fileio import write_json
from roboflow4d.reproduce.stages import portable

ROOT = Path(__file__).parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the run folder (train-flow's or train-policy's --out)")
    parser.add_argument("name", help="the checkpoint's folder name under checkpoints/")
    parser.add_argument("--work", type=Path, default=Path("runs/reproduce"), help="the reproduction's work folder")
    parser.add_argument("--record", nargs="*", default=[], metavar="NAME=FILE",
                        help="further JSON records to ship under NAME (default: the run's train_config.json "
                             "and eval_val.json)")
    args = parser.parse_args()
    if Path(args.name).name != args.name or args.name.startswith("."):
        raise SystemExit(f"{args.name!r} is not a folder name: give the name alone, e.g. pushcube-push")
    out = ROOT / "checkpoints" / args.name
    if out.exists():
        raise SystemExit(f"{out} exists: remove it first to replace a shipped checkpoint on purpose")
    weights = sorted((args.run / "model").glob("*.safetensors")) + sorted((args.run / "model").glob("*config.json"))
    if len(weights) != 2:
        raise SystemExit(f"{args.run / 'model'} should hold one weights file and its config; found {weights}")
    records = {"train_config.json": args.run / "train_config.json", "eval_val.json": args.run / "eval_val.json"}
    records.update(dict((name, Path(path)) for name, path in (r.split("=", 1) for r in args.record)))
    missing = [str(p) for p in records.values() if not p.is_file()]
    if missing:
        raise SystemExit(f"missing records: {', '.join(missing)}")
    staging = out.with_name(out.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for path in weights:
        shutil.copy2(path, staging / path.name)
    for name, path in records.items():
        write_json(staging / name, portable(json.loads(path.read_text()), args.work.resolve()))
    staging.rename(out)
    print(f"{out}: " + ", ".join(sorted(p.name for p in out.iterdir())))


if __name__ == "__main__":
    main()
