"""Where a world model's flow error is: at the start keyframe (locating the gripper) or at the goal, per
atomic-task segment, on one split of a flow file, beside the static baseline's horizon error. The centroid
error (the mean of the points, predicted against true, at the goal) tells where the gripper goes apart from
which point is which; the shape error (each point's error about the centroid, at the goal) is the rest.
Start and horizon errors are also split by whether the camera sees the point at the start frame; the
shares of points seen at the start and at the goal keyframe are given too. On tasks
of several atomic tasks, the lean toward the next goal tells imprecision
from confusion: where the predicted goal centroid lies on the line from the true goal (0) to the goal of
the episode's next atomic task (1), median over the samples that have one. For a model with table
keypoints, the distance in the table plane from the goal centroid to the nearest keypoint, beside the same
for the keypoints of a sample half the split away (another scene): whether a keypoint follows the goal;
with a goal (``ModelConfig.goal``), also how far the goal read from the keypoints (given to the FlowDiT) is from
the true goal centroid, in 3D, the mean of that offset (its bias, world frame) and the slope of the read height
against the true one (below 1: heights pulled toward their mean). With ``--given-goal`` (models with a goal)
every plan is given the true goal centroid in place of the goal the model reads: how good the plans would be,
were the goal read exactly, for a FlowDiT trained on the goals it read. Each atomic task's samples are also
grouped by how far into the task they start (:func:`task_progress`): a plan that starts near its task's end has
little left to get wrong, so its error beside the static baseline's tells whether the model sees that it is
nearly there.

usage: python scripts/flow_error_breakdown.py --model DIR --flows FILE.h5 [--split val] [--max-samples 400]
                                              [--given-goal]

Prints a markdown table and, with --out, writes it as JSON. Sampling uses the model's own settings, seed 0.
"""

from __future__ import annotations

import argparse
import sys
import time

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.evaluate.flow_metrics import flow_errors
from roboflow4d.fileio import provenance, write_json
from roboflow4d.model.roboflow4d import RoboFlow4D


def breakdown(model_dir: str, flows: str, split: str, max_samples: int, seed: int = 0,
              given_goal: bool = False) -> list[dict]:
    model = RoboFlow4D.from_pretrained(model_dir)
    dataset = FlowDataset(flows, split)
    chosen = np.linspace(0, len(dataset) - 1, min(max_samples, len(dataset))).astype(int)
    with h5py.File(flows) as f:
        episodes = f["episode"][()][dataset.indices]
        every_segment = f["segment"][()][dataset.indices]
        start_t = f["start_t"][()][dataset.indices]
        flow = f["flow"][()][dataset.indices]
    ends = flow[:, :, -1].mean(1)  # each sample's goal centroid, (S, 3)
    progress = task_progress(episodes, every_segment, start_t, flow[:, :, 0].mean(1), ends)[chosen]
    segments = every_segment[chosen]
    # where each atomic task of each episode ends: every sample of it is cut at the same end
    segment_goal = {}
    for e, g in {(int(e), int(g)) for e, g in zip(episodes, every_segment, strict=True)}:
        segment_goal[e, g] = ends[(episodes == e) & (every_segment == g)].mean(0)
    next_goal = [segment_goal.get((int(episodes[i]), int(every_segment[i]) + 1)) for i in chosen]
    generator = torch.Generator().manual_seed(seed)
    starts, goals, displacements, statics, centroids, predicted_goals = [], [], [], [], [], []
    point_starts, point_goals, seen, seen_goal, shapes, keypoints, read_goals = [], [], [], [], [], [], []
    for batch in DataLoader(Subset(dataset, chosen.tolist()), batch_size=32, collate_fn=collate_samples):
        true = batch["flow"]
        goal = true[:, :, -1].mean(1) if given_goal else None
        pred = model.plan(batch["images"], batch["instruction"], batch["query_uv"], generator=generator,
                          goal=goal)[:, 0]
        starts.append(torch.linalg.norm(pred[:, :, 0] - true[:, :, 0], dim=-1).mean(-1))
        goals.append(flow_errors(pred, true)["horizon_l2"])
        statics.append(flow_errors(true[:, :, :1].expand_as(true), true)["horizon_l2"])
        moved = (pred[:, :, -1] - pred[:, :, 0]) - (true[:, :, -1] - true[:, :, 0])
        displacements.append(torch.linalg.norm(moved, dim=-1).mean(-1))
        centroids.append(torch.linalg.norm(pred[:, :, -1].mean(1) - true[:, :, -1].mean(1), dim=-1))
        predicted_goals.append(pred[:, :, -1].mean(1))
        point_starts.append(torch.linalg.norm(pred[:, :, 0] - true[:, :, 0], dim=-1))  # (B, N)
        point_goals.append(torch.linalg.norm(pred[:, :, -1] - true[:, :, -1], dim=-1))
        seen.append(batch["visibility"][:, :, 0] > 0.5)
        seen_goal.append(batch["visibility"][:, :, -1] > 0.5)
        about = [x[:, :, -1] - x[:, :, -1].mean(1, keepdim=True) for x in (pred, true)]  # about the centroid
        shapes.append(torch.linalg.norm(about[0] - about[1], dim=-1).mean(-1))
        if model.goal is not None:
            keypoints.append(model.locate_keypoints(batch["images"])[0])
            read_goals.append(model.read_goal(batch["images"], batch["instruction"], batch["query_uv"]))
    start, goal, displacement, static, centroid, shape = (
        torch.cat(x).numpy() for x in (starts, goals, displacements, statics, centroids, shapes))
    point_start, point_goal, seen, seen_goal = (torch.cat(x).numpy()
                                                for x in (point_starts, point_goals, seen, seen_goal))
    lean = np.full(len(chosen), np.nan)
    for k, (predicted, true_goal, following) in enumerate(zip(torch.cat(predicted_goals).numpy(), ends[chosen],
                                                              next_goal, strict=True)):
        if following is not None:
            axis = following - true_goal
            lean[k] = float((predicted - true_goal) @ axis / max(float(axis @ axis), 1e-12))
    nearest = _nearest_keypoint(torch.cat(keypoints).numpy(), ends[chosen]) if keypoints else None
    read_offset = torch.cat(read_goals).numpy() - ends[chosen] if read_goals else None
    read_error = np.linalg.norm(read_offset, axis=-1) if read_goals else None
    rows = []
    groups = [("all", np.ones_like(segments, dtype=bool))] + [
        (f"segment {s}", segments == s) for s in np.unique(segments)]
    for s in np.unique(segments):
        for low, high in zip(PROGRESS_BINS[:-1], PROGRESS_BINS[1:], strict=True):
            keep = (segments == s) & (progress >= low) & (progress < high)
            if keep.any():
                groups.append((f"segment {s}, progress {low:g}-{high:g}", keep))
    for name, keep in groups:
        rows.append({"samples": name, "count": int(keep.sum()), "start_m": float(start[keep].mean()),
                     "horizon_l2_m": float(goal[keep].mean()),
                     "displacement_error_m": float(displacement[keep].mean()),
                     "centroid_error_m": float(centroid[keep].mean()),
                     "shape_error_m": float(shape[keep].mean()),
                     "seen_at_start": float(seen[keep].mean()),
                     "seen_at_goal": float(seen_goal[keep].mean()),
                     **_by_visibility(point_start[keep], point_goal[keep], seen[keep]),
                     "static_horizon_l2_m": float(static[keep].mean()),
                     "lean_to_next_goal": (float(np.nanmedian(lean[keep])) if np.isfinite(lean[keep]).any()
                                           else None)})
        if nearest is not None:
            rows[-1].update({k: float(v[keep].mean()) for k, v in nearest.items() if k != "each"})
            rows[-1]["keypoint_to_goal_xy_m_each"] = np.median(nearest["each"][keep], 0).tolist()
        if read_error is not None:
            rows[-1]["read_goal_error_m"] = float(read_error[keep].mean())
            rows[-1]["read_goal_bias_m"] = read_offset[keep].mean(0).round(5).tolist()
            true_z = ends[chosen][keep, 2]
            if keep.sum() > 2 and np.ptp(true_z) > 1e-3:  # read height against true height: 1 reads them all
                rows[-1]["read_height_slope"] = float(np.polyfit(true_z, true_z + read_offset[keep, 2], 1)[0])
    return rows


PROGRESS_BINS = (0.0, 0.1, 0.4, 0.7, np.inf)  # how far into its atomic task a sample starts


def task_progress(episodes: np.ndarray, segments: np.ndarray, start_t: np.ndarray, starts: np.ndarray,
                  ends: np.ndarray) -> np.ndarray:
    """(S,) how far into its atomic task each sample starts: the distance its points' start centroid
    (``starts``, (S, 3)) has moved from that of the task's first sample in the episode (the smallest
    ``start_t`` among the samples given), over the distance from there to the sample's goal centroid
    (``ends``); 0 at the task's start, about 1 at its end."""
    progress = np.zeros(len(episodes))
    for e, g in {(int(e), int(g)) for e, g in zip(episodes, segments, strict=True)}:
        members = np.flatnonzero((episodes == e) & (segments == g))
        first = starts[members[np.argmin(start_t[members])]]
        whole = np.linalg.norm(ends[members] - first, axis=-1)
        progress[members] = np.linalg.norm(starts[members] - first, axis=-1) / np.maximum(whole, 1e-6)
    return progress


def _nearest_keypoint(points: np.ndarray, goals: np.ndarray) -> dict[str, np.ndarray]:
    """Per sample, the distance in the table plane from its goal centroid (S, 3) to the nearest of its
    keypoints (S, K, 3), to the nearest keypoint of the sample half the split away, and to each of its
    keypoints (``each``, (S, K)); and in 3D to the nearest of its keypoints (heights count: with
    ``keypoint_heights`` the keypoints leave the plane)."""
    def distances(p):
        return np.linalg.norm(p[:, :, :2] - goals[:, None, :2], axis=-1)

    own = distances(points)
    return {"keypoint_to_goal_xy_m": own.min(1),
            "other_scene_keypoint_to_goal_xy_m": distances(np.roll(points, len(points) // 2, axis=0)).min(1),
            "keypoint_to_goal_3d_m": np.linalg.norm(points - goals[:, None], axis=-1).min(1),
            "each": own}


def _by_visibility(start: np.ndarray, goal: np.ndarray, seen: np.ndarray) -> dict:
    """Mean per-point start and horizon errors of the points seen / hidden at the start frame (None if none)."""
    def mean(values, where):
        return float(values[where].mean()) if where.any() else None

    return {"start_m_seen": mean(start, seen), "start_m_hidden": mean(start, ~seen),
            "horizon_l2_m_seen": mean(goal, seen), "horizon_l2_m_hidden": mean(goal, ~seen)}


def _cm(value) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--flows", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--max-samples", type=int, default=400)
    parser.add_argument("--given-goal", action="store_true",
                        help="give every plan the true goal centroid (models with a goal)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    start = time.time()
    rows = breakdown(args.model, args.flows, args.split, args.max_samples, given_goal=args.given_goal)
    print("| samples | count | start error (m) | horizon L2 (m) | displacement error at the goal (m) "
          "| centroid error at the goal (m) | static (m) | lean to the next goal |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        lean = "-" if r["lean_to_next_goal"] is None else f"{r['lean_to_next_goal']:.2f}"
        print(f"| {r['samples']} | {r['count']} | {r['start_m']:.4f} | {r['horizon_l2_m']:.4f} | "
              f"{r['displacement_error_m']:.4f} | {r['centroid_error_m']:.4f} | {r['static_horizon_l2_m']:.4f} | "
              f"{lean} |")
    print()
    print("| samples | shape error at the goal (cm) | points seen at the start | at the goal "
          "| start error, seen / hidden (cm) | horizon L2, seen / hidden (cm) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['samples']} | {_cm(r['shape_error_m'])} | {r['seen_at_start']:.0%} | {r['seen_at_goal']:.0%} | "
              f"{_cm(r['start_m_seen'])} / {_cm(r['start_m_hidden'])} | "
              f"{_cm(r['horizon_l2_m_seen'])} / {_cm(r['horizon_l2_m_hidden'])} |")
    print()
    print("| samples | count | horizon L2 (cm) | static (cm) |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        if "progress" in r["samples"]:
            print(f"| {r['samples']} | {r['count']} | {_cm(r['horizon_l2_m'])} | {_cm(r['static_horizon_l2_m'])} |")
    if "keypoint_to_goal_xy_m" in rows[0]:
        print()
        print("| samples | nearest keypoint to the goal, in the table plane (cm) "
              "| the same, another scene's keypoints (cm) | nearest in 3D (cm) | each keypoint, median (cm) |")
        print("| --- | --- | --- | --- | --- |")
        for r in rows:
            each = " ".join(f"{100 * d:.1f}" for d in r["keypoint_to_goal_xy_m_each"])
            print(f"| {r['samples']} | {_cm(r['keypoint_to_goal_xy_m'])} "
                  f"| {_cm(r['other_scene_keypoint_to_goal_xy_m'])} | {_cm(r['keypoint_to_goal_3d_m'])} | {each} |")
    if "read_goal_error_m" in rows[0]:
        print()
        print("| samples | the goal read from the keypoints, 3D error (cm) | its mean offset x y z (cm) "
              "| read height / true height (slope) | centroid error of the plan (cm) |")
        print("| --- | --- | --- | --- | --- |")
        for r in rows:
            bias = " ".join(f"{100 * v:+.1f}" for v in r["read_goal_bias_m"])
            slope = f"{r['read_height_slope']:.2f}" if "read_height_slope" in r else "-"
            print(f"| {r['samples']} | {_cm(r['read_goal_error_m'])} | {bias} | {slope} "
                  f"| {_cm(r['centroid_error_m'])} |")
    if args.out:
        write_json(args.out, {"model": args.model, "flows": args.flows, "split": args.split,
                              "given_goal": args.given_goal, "rows": rows, "seconds": time.time() - start,
                              **provenance(["python", *sys.argv])})


if __name__ == "__main__":
    main()
