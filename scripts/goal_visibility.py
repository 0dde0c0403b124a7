"""How much of PickCube-v1's goal sphere the camera sees at each sample's start frame, and a model's error
by it.

The carry of PickCube ends at a goal sphere in mid-air. A world model that reads the goal from the start
frame can only place it where the sphere is in view: the arm, or the cube in the gripper, often hides it.
This script counts the sphere's pixels (from the demos' segmentation, the id of the task's ``goal_site``)
at every sample's start frame and history frames, as a fraction of the most the episode ever shows
(the goal does not move, nor does the camera), and groups the samples by it: hidden (0), partly seen
(below ``--seen``) and seen. With ``--model`` it also gives the model's horizon error (the last keyframe,
mean over points, sampled as ``eval-flow`` does, seed 0) and the static baseline's in each group.

usage: python scripts/goal_visibility.py --flows data/pick300_flows.h5 --demos data/PickCube-v1 data/PickCube-v1b
                                         [--split val] [--model DIR] [--seen 0.8] [--out FILE.json]

The demo folders are matched to the flow file's episode names by their folder name.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.flow_metrics import flow_errors
from roboflow4d.fileio import write_json
from roboflow4d.model.roboflow4d import RoboFlow4D


def goal_segmentation_id(env_id: str) -> int:
    """The segmentation id of the task's goal marker (``goal_site``) in its camera images."""
    from roboflow4d.envs.maniskill import make_env

    env = make_env(env_id, render=True)
    try:
        env.reset(seed=0)
        site = getattr(env.unwrapped, "goal_site", None)
        if site is None:
            raise RoboFlow4DError(f"{env_id} has no goal_site: this script measures tasks with a goal marker")
        return int(np.asarray(site.per_scene_id).reshape(-1)[0])
    finally:
        env.close()


def goal_pixels(demo: Path, goal_id: int) -> np.ndarray:
    """(T,) how many pixels of each frame of one demo show the goal marker."""
    with h5py.File(demo) as f:
        return (f["obs/segmentation"][()] == goal_id).sum((1, 2))


def visible_fractions(flows: str, demos: list[str], split: str, goal_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of ``split``: the goal's visible fraction at its start frame and the most of it seen in
    any of its frames (start and history), each as a fraction of the episode's most."""
    folders = {Path(d).name: Path(d) for d in demos}
    dataset = FlowDataset(flows, split)
    with h5py.File(flows) as f:
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["episode_names"][()]]
        episodes = f["episode"][()][dataset.indices]
        start = f["start_t"][()][dataset.indices]
        history = f["history_t"][()][dataset.indices]
    counts = {}
    for e in np.unique(episodes):
        folder, episode = names[e].split("/")
        if folder not in folders:
            raise RoboFlow4DError(f"episode {names[e]} of {flows} is in no --demos folder named {folder!r}")
        counts[e] = goal_pixels(folders[folder] / f"{episode}.h5", goal_id)
    at_start, at_best = np.zeros(len(start)), np.zeros(len(start))
    for i, (e, t, h) in enumerate(zip(episodes, start, history, strict=True)):
        most = max(int(counts[e].max()), 1)
        at_start[i] = counts[e][t] / most
        at_best[i] = max(counts[e][t], *counts[e][h]) / most
    return at_start, at_best


def horizon_errors(model_dir: str, flows: str, split: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of ``split``: the model's and the static baseline's horizon error (metres)."""
    model = RoboFlow4D.from_pretrained(model_dir)
    generator = torch.Generator().manual_seed(seed)
    model_errors, static_errors = [], []
    for batch in DataLoader(FlowDataset(flows, split), batch_size=32, collate_fn=collate_samples):
        pred = model.plan(batch["images"], batch["instruction"], batch["query_uv"], generator=generator)[:, 0]
        true = batch["flow"]
        model_errors.append(flow_errors(pred, true)["horizon_l2"])
        static_errors.append(flow_errors(true[:, :, :1].expand_as(true), true)["horizon_l2"])
    return torch.cat(model_errors).numpy(), torch.cat(static_errors).numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flows", required=True)
    parser.add_argument("--demos", nargs="+", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--model", default=None)
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--seen", type=float, default=0.8)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()

    goal_id = goal_segmentation_id(args.env_id)
    at_start, at_best = visible_fractions(args.flows, args.demos, args.split, goal_id)
    with h5py.File(args.flows) as f:
        segments = f["segment"][()][FlowDataset(args.flows, args.split).indices]
    errors = horizon_errors(args.model, args.flows, args.split) if args.model else None
    groups = {"hidden": at_start == 0, "partly seen": (at_start > 0) & (at_start < args.seen),
              "seen": at_start >= args.seen}
    rows = []
    print(f"| segment | goal at the start frame | samples | share | hidden in every frame it has |"
          f"{' horizon_l2 (cm) | static (cm) |' if errors else ''}")
    print(f"| --- | --- | --- | --- | --- |{' --- | --- |' if errors else ''}")
    for segment in np.unique(segments):
        here = segments == segment
        for name, group in groups.items():
            keep = here & group
            row = {"segment": int(segment), "goal_at_start": name, "samples": int(keep.sum()),
                   "share": float(keep.sum() / max(here.sum(), 1)),
                   "hidden_in_all_frames": float((at_best[keep] == 0).mean()) if keep.any() else None}
            if errors is not None:
                row["horizon_l2_m"] = float(errors[0][keep].mean()) if keep.any() else None
                row["static_horizon_l2_m"] = float(errors[1][keep].mean()) if keep.any() else None
            rows.append(row)
            tail = (f" {100 * row['horizon_l2_m']:.1f} | {100 * row['static_horizon_l2_m']:.1f} |"
                    if errors is not None and keep.any() else (" - | - |" if errors is not None else ""))
            hidden = f"{row['hidden_in_all_frames']:.2f}" if keep.any() else "-"
            print(f"| {segment} | {name} | {row['samples']} | {row['share']:.2f} | {hidden} |{tail}")
    if args.out:
        write_json(args.out, {"flows": args.flows, "split": args.split, "model": args.model,
                              "goal_segmentation_id": goal_id, "seen_threshold": args.seen, "rows": rows})


if __name__ == "__main__":
    main()
