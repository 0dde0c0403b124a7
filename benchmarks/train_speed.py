"""How many world-model training steps fit a time budget? A printed table, also written as JSON.

usage: python benchmarks/train_speed.py --flows FILE.h5 [--preset cpu-tiny] [--batch-sizes 16 32]
                                        [--threads 1 2] [--steps 30] [--budget-min 45] [--out FILE.json]
                                        [--variants "" "goal={},goal.image_size=128"]
                                        [--goal-views VIEWS.h5]

Each row runs ``train_flow`` itself (the training loop of ``roboflow4d train-flow``, data loading included)
for ``--steps`` steps in a scratch folder, at one batch size and one torch thread count, and times every
step from the run's own metrics log. The first 5 steps are warm-up and left out; the row gives the median
and p90 seconds per step and how many steps the budget holds at the median. All rows run in the same
process one after the other. Run it on a quiet machine: other load makes every row slower. ``--variants``
times the preset with other options, side by side: each variant is a comma-separated list of the
``train-flow --set`` assignments ("" is the preset as it is); the item ``+goal_views`` in a variant trains
it with the ``--goal-views`` file as well (``train-flow --goal-views``).
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from roboflow4d.config import override
from roboflow4d.model.config import ModelConfig, preset
from roboflow4d.model.train import train_flow
from roboflow4d.training import TrainConfig

WARMUP_STEPS = 5


GOAL_VIEWS_ITEM = "+goal_views"


def step_seconds(flows: Path, model: ModelConfig, batch_size: int, threads: int, steps: int,
                 goal_views: Path | None = None) -> list[float]:
    """Seconds of each training step after the warm-up, from the metrics log of a scratch run."""
    torch.set_num_threads(threads)
    config = TrainConfig(steps=10**6, batch_size=batch_size, log_every=1, eval_every=10**9, save_every=10**9,
                         seed=0)
    with tempfile.TemporaryDirectory() as scratch:
        train_flow(flows, scratch, model, config, goal_views=goal_views, progress=False,
                   stop_after=steps + WARMUP_STEPS)
        log = [json.loads(line) for line in (Path(scratch) / "metrics.jsonl").read_text().splitlines()]
    clock = [record["seconds"] for record in log]
    return np.diff(clock)[WARMUP_STEPS - 1:].tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flows", required=True, type=Path)
    parser.add_argument("--preset", default="cpu-tiny")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[16, 32])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=30, help="timed steps per row, after 5 of warm-up")
    parser.add_argument("--budget-min", type=float, default=45.0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--variants", nargs="+", default=[""],
                        help='comma-separated --set assignments per variant; "" is the preset as it is')
    parser.add_argument("--goal-views", type=Path, default=None,
                        help=f"the goal views file of the variants that list {GOAL_VIEWS_ITEM}")
    args = parser.parse_args()

    rows = []
    for variant in args.variants:
        items = [a for a in re.split(r",(?![^\[]*\])", variant) if a]  # not the commas of a [list]
        views = args.goal_views if GOAL_VIEWS_ITEM in items else None
        if GOAL_VIEWS_ITEM in items and views is None:
            parser.error(f"the variant {variant!r} lists {GOAL_VIEWS_ITEM}: give --goal-views")
        model = override(preset(args.preset), [a for a in items if a != GOAL_VIEWS_ITEM])
        for batch_size in args.batch_sizes:
            for threads in args.threads:
                seconds = step_seconds(args.flows, model, batch_size, threads, args.steps, views)
                median = statistics.median(seconds)
                rows.append({"variant": variant or "preset", "batch_size": batch_size, "threads": threads,
                             "median_s": median,
                             "p90_s": float(np.percentile(seconds, 90)), "samples_per_s": batch_size / median,
                             "steps_in_budget": int(args.budget_min * 60 / median), "timed_steps": len(seconds)})
    print(f"{args.preset}, {args.flows.name}, {platform.machine()}, torch {torch.__version__}, "
          f"{time.strftime('%Y-%m-%d')}; budget {args.budget_min:g} min")
    print("| variant | batch | threads | s per step (median / p90) | samples per s | steps in the budget |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['variant']} | {r['batch_size']} | {r['threads']} | {r['median_s']:.3f} / {r['p90_s']:.3f} | "
              f"{r['samples_per_s']:.1f} | {r['steps_in_budget']} |")
    if args.out:
        args.out.write_text(json.dumps({"preset": args.preset, "flows": args.flows.name, "rows": rows,
                                        "budget_min": args.budget_min, "machine": platform.machine(),
                                        "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")},
                                       indent=2) + "\n")


if __name__ == "__main__":
    main()
