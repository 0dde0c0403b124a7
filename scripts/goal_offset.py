"""How far each sample's goal (the mean of the gripper's points at the last keyframe, what a world model's
goal reading is trained toward) is from the tool centre point (TCP) there, per atomic task of a flow
file: the mean offset, and how far each sample's offset lies from it. The TCP ends where the task puts it
(PickCube: on the cube for the reach, at the goal sphere for the carry), so a reading that found that
point exactly and added a constant offset would still be off by that spread, which the gripper's
orientation makes.

usage: python scripts/goal_offset.py --flows FILE.h5 --demos DIR [DIR ...] [--split train] [--out FILE.json]

The demos are the folders the flow file was made from (their proprio/tcp_pose is read).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import write_json


def episode_files(dataset: FlowDataset, demos: list[str]) -> dict[int, Path]:
    """The demo file of each episode of ``dataset``, by episode index: its name ("folder/episode") is
    matched to the ``demos`` folder of that name."""
    folders = {Path(d).name: Path(d) for d in demos}
    with h5py.File(dataset.path) as f:
        episodes = np.unique(f["episode"][()][dataset.indices])
    files = {}
    for e in episodes:
        folder, episode = dataset.episode_names[e].split("/")
        if folder not in folders:
            raise RoboFlow4DError(f"episode {dataset.episode_names[e]} of {dataset.path} is in no --demos "
                                  f"folder named {folder!r}")
        files[int(e)] = folders[folder] / f"{episode}.h5"
    return files


def goal_offsets(dataset: FlowDataset, demos: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of ``dataset``: its goal minus the TCP's position at its last keyframe, (S, 3) metres,
    and its atomic task (segment), (S,)."""
    with h5py.File(dataset.path) as f:
        episodes = f["episode"][()][dataset.indices]
        segments = f["segment"][()][dataset.indices]
        last = f["keyframe_t"][()][dataset.indices, -1]
        goals = f["flow"][:, :, -1][dataset.indices].mean(1)  # the last keyframe only
    tcp = {}
    for e, path in episode_files(dataset, demos).items():
        with h5py.File(path) as f:
            tcp[e] = f["proprio/tcp_pose"][()][:, :3]
    at_end = np.stack([tcp[int(e)][t] for e, t in zip(episodes, last, strict=True)])
    return goals - at_end, segments


def summary(offsets: np.ndarray, segments: np.ndarray) -> list[dict]:
    """Per atomic task (and all): the count, the mean offset (3,) and the mean distance of the samples'
    offsets from it, metres."""
    rows = []
    for name, keep in [("all", np.ones(len(segments), dtype=bool))] + [
            (f"segment {s}", segments == s) for s in np.unique(segments)]:
        mean = offsets[keep].mean(0)
        rows.append({"samples": name, "count": int(keep.sum()), "mean_offset_m": mean.tolist(),
                     "spread_m": float(np.linalg.norm(offsets[keep] - mean, axis=-1).mean())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flows", required=True)
    parser.add_argument("--demos", nargs="+", required=True)
    parser.add_argument("--split", default="train")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    rows = summary(*goal_offsets(FlowDataset(args.flows, args.split), args.demos))
    print("| samples | count | mean offset of the goal from the TCP, x y z (cm) | spread about it (cm) |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        mean = " ".join(f"{100 * v:.2f}" for v in r["mean_offset_m"])
        print(f"| {r['samples']} | {r['count']} | {mean} | {100 * r['spread_m']:.2f} |")
    if args.out:
        write_json(args.out, {"flows": args.flows, "demos": args.demos, "split": args.split, "rows": rows})


if __name__ == "__main__":
    main()
