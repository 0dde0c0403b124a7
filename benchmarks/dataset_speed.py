"""How long does one flow-file sample take to load? A printed table, also written as JSON.

usage: python benchmarks/dataset_speed.py --flows FILE.h5 [FILE.h5 ...] [--items 200] [--seed 0] [--out FILE.json]

For each flow file, ``FlowDataset`` items are read in a random order (as a shuffled training loader reads
them), and the median and p90 milliseconds per item are printed. Beside it, the same samples' history
frames are read two ways: with one h5py list index per sample (``rgb[[t0, t1]]``) and with one read per
frame, which is what the dataset does. Files made with ``make-flows --first-frame`` have histories that
reach back to frame 0, far from the start frame; there the two ways differ most.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import h5py
import numpy as np

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.fileio import write_json


def _milliseconds(read, items) -> list[float]:
    times = []
    for item in items:
        start = time.perf_counter()
        read(item)
        times.append(1000 * (time.perf_counter() - start))
    return times


def _summary(times: list[float]) -> dict:
    return {"median_ms": statistics.median(times), "p90_ms": float(np.percentile(times, 90))}


def measure(flows: Path, items: int, seed: int) -> dict:
    dataset = FlowDataset(flows, "train")
    order = np.random.default_rng(seed).permutation(len(dataset))[:items]
    with h5py.File(flows) as f:
        episodes, history = f["episode"][()][dataset.indices], f["history_t"][()][dataset.indices]
        rgb = {int(e): f[f"episodes/{int(e)}/rgb"] for e in np.unique(episodes)}

        def list_index(item):
            frames, inverse = np.unique(history[item], return_inverse=True)
            return rgb[int(episodes[item])][frames][inverse]

        def per_frame(item):
            return np.stack([rgb[int(episodes[item])][int(t)] for t in history[item]])

        frames = {"list_index": _summary(_milliseconds(list_index, order)),
                  "per_frame": _summary(_milliseconds(per_frame, order))}
    return {"flows": str(flows), "items": len(order), "first_frame": dataset.first_frame,
            "dataset_item": _summary(_milliseconds(dataset.__getitem__, order)), "history_frames": frames}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flows", required=True, type=Path, nargs="+")
    parser.add_argument("--items", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    rows = [measure(flows, args.items, args.seed) for flows in args.flows]
    print("| flows | first frame | dataset item, median (p90) ms | history frames by list index | one read per frame |")
    print("| --- | --- | --- | --- | --- |")
    for row in rows:
        item, frames = row["dataset_item"], row["history_frames"]
        print(f"| {Path(row['flows']).name} | {row['first_frame']} | {item['median_ms']:.2f} ({item['p90_ms']:.2f}) "
              f"| {frames['list_index']['median_ms']:.2f} ({frames['list_index']['p90_ms']:.2f}) "
              f"| {frames['per_frame']['median_ms']:.2f} ({frames['per_frame']['p90_ms']:.2f}) |")
    if args.out:
        write_json(args.out, {"machine": platform.processor() or platform.machine(), "seed": args.seed,
                              "rows": rows})


if __name__ == "__main__":
    main()
