"""Seconds per collected demo, with the simulator's torch on one thread (as shipped) and on torch's default.

usage: python benchmarks/collect_speed.py [--env PushCube-v1] [--demos 8]
Run it on a quiet machine: any other load changes both rows.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from unittest import mock

import torch

from roboflow4d.config import CollectConfig
from roboflow4d.data.collect import collect


def run(env_id: str, demos: int, single_thread: bool) -> tuple[float, float]:
    config = CollectConfig(env_id=env_id, num_demos=demos, seed=0)
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        if single_thread:
            report = collect(config, out, progress=False)
        else:  # keep torch's default thread count inside collect
            with mock.patch.object(torch, "set_num_threads"):
                report = collect(config, out, progress=False)
        total = time.perf_counter() - start
    return report.seconds / len(report.kept), total


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="PushCube-v1")
    parser.add_argument("--demos", type=int, default=8)
    args = parser.parse_args()
    default_threads = torch.get_num_threads()
    rows = [("1 (shipped)", *run(args.env, args.demos, True)),
            (f"{default_threads} (torch default)", *run(args.env, args.demos, False))]
    print(f"{args.env}, {args.demos} demos per row, 128x128 RGB + depth + segmentation")
    print("| torch threads | s per demo | whole run s (incl. env creation) |\n| --- | --- | --- |")
    for name, per_demo, total in rows:
        print(f"| {name} | {per_demo:.2f} | {total:.1f} |")
