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

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.flow_metrics import sample_errors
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


def visible_fractions(dataset: FlowDataset, demos: list[str], goal_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of ``dataset``: the goal's visible fraction at its start frame and the most of it seen in
    any of its frames (start and history), each as a fraction of the episode's most."""
    with h5py.File(dataset.path) as f:
        episodes = f["episode"][()][dataset.indices]
        start = f["start_t"][()][dataset.indices]
        history = f["history_t"][()][dataset.indices]
    counts = {e: goal_pixels(path, goal_id) for e, path in episode_files(dataset, demos).items()}
    at_start, at_best = np.zeros(len(start)), np.zeros(len(start))
    for i, (e, t, h) in enumerate(zip(episodes, start, history, strict=True)):
        most = max(int(counts[e].max()), 1)
        at_start[i] = counts[e][t] / most
        at_best[i] = max(counts[e][t], *counts[e][h]) / most
    return at_start, at_best


def horizon_errors(model_dir: str, flows: str, dataset: FlowDataset) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of ``dataset``: the model's and the static baseline's horizon error (metres), as
    ``eval-flow`` samples them (seed 0)."""
    mean_displacement = FlowDataset(flows, "train").stats["displacement_mean"]
    errors, _ = sample_errors(RoboFlow4D.from_pretrained(model_dir), dataset, mean_displacement, progress=False)
    return tuple(torch.cat(errors[f"{name}/horizon_l2"]).numpy() for name in ("model", "static"))


def _cm(metres: float | None) -> str:
    return "-" if metres is None else f"{100 * metres:.1f}"


def goal_parser(description: str) -> argparse.ArgumentParser:
    """The options this script shares with goal_reading.py: the flow file and its demos, the split, a model,
    the task, and the visible fraction that counts as seen."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--flows", required=True)
    parser.add_argument("--demos", nargs="+", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--model", default=None)
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--seen", type=float, default=0.8)
    parser.add_argument("--out", default=None)
    return parser


def main() -> None:
    args = goal_parser(__doc__.splitlines()[0]).parse_args()

    goal_id = goal_segmentation_id(args.env_id)
    dataset = FlowDataset(args.flows, args.split)
    at_start, at_best = visible_fractions(dataset, args.demos, goal_id)
    with h5py.File(args.flows) as f:
        segments = f["segment"][()][dataset.indices]
    errors = horizon_errors(args.model, args.flows, dataset) if args.model else None
    groups = {"hidden": at_start == 0, "partly seen": (at_start > 0) & (at_start < args.seen),
              "seen": at_start >= args.seen}
    rows = []
    for segment in np.unique(segments):
        here = segments == segment
        for name, group in groups.items():
            keep = here & group
            row = {"segment": int(segment), "goal_at_start": name, "samples": int(keep.sum()),
                   "share": float(keep.sum() / max(here.sum(), 1)),
                   "hidden_in_all_frames": float((at_best[keep] == 0).mean()) if keep.any() else None}
            if errors is not None:
                row["horizon_l2_m"], row["static_horizon_l2_m"] = (
                    float(e[keep].mean()) if keep.any() else None for e in errors)
            rows.append(row)
    extra = " horizon_l2 (cm) | static (cm) |" if errors is not None else ""
    print(f"| segment | goal at the start frame | samples | share | hidden in every frame it has |{extra}")
    print(f"| --- | --- | --- | --- | --- |{' --- | --- |' if errors is not None else ''}")
    for row in rows:
        hidden = "-" if row["hidden_in_all_frames"] is None else f"{row['hidden_in_all_frames']:.2f}"
        tail = (f" {_cm(row['horizon_l2_m'])} | {_cm(row['static_horizon_l2_m'])} |" if errors is not None
                else "")
        print(f"| {row['segment']} | {row['goal_at_start']} | {row['samples']} | {row['share']:.2f} | {hidden} |{tail}")
    if args.out:
        write_json(args.out, {"flows": args.flows, "split": args.split, "model": args.model,
                              "goal_segmentation_id": goal_id, "seen_threshold": args.seen, "rows": rows})


if __name__ == "__main__":
    main()
