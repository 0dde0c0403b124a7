"""Where a goal reader (``goal_reader``) goes wrong, per atomic task: in the image or in the height.

For each sample the reader is trained to find a pixel: the goal (the mean of the gripper's points at the
last keyframe) minus the reader's offset (``goal_reader_offset``), projected with the training camera.
This reports how far the reader's expected pixel is from it (pixels of the frame the reader reads), how
far the height it reads is from that point's, the 3D error of the goal it reads, and how peaked its map
is (the largest cell's probability), on a seeded random subset of a split; with
``goal_reader_frame="either"`` (or with ``goal_reader_fallback_peak``), of the reading its gate (or
its fallback rule) chooses, and how often that is the start frame's.
It also splits the 3D error in two: the goal lifted from the reader's pixel to the true height (the
pixel's share alone) and from the true pixel to the reader's height (the height's share alone); a point
far along an oblique ray moves more than its height does.

With ``--demos`` (the folders the flow file was made from, as for ``goal_visibility.py``) the samples of
each atomic task are also grouped by whether the goal marker (PickCube's sphere, from the demos'
segmentation) shows in the oldest history frame (with ``make-flows --first-frame`` the episode's first,
what a reader of ``goal_reader_frame="oldest"`` reads), only in the start frame, or in neither.

With ``--force-frame oldest|start`` a reader of either frame is reported as if its gate always chose
that frame's reader (the weights on disk are not changed).

usage: python scripts/goal_reader_report.py --model DIR --flows FILE.h5 [--split val] [--samples 300]
                                            [--demos DIR [DIR ...]] [--force-frame F] [--out FILE.json]
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import write_json
from roboflow4d.model.flow_space import project_to_image
from roboflow4d.model.frame_choice import read_map, start_chosen
from roboflow4d.model.goal_reader import peak_pixel
from roboflow4d.model.keypoints import lift_to_plane
from roboflow4d.model.roboflow4d import RoboFlow4D


@torch.inference_mode()
def reader_errors(model: RoboFlow4D, dataset: FlowDataset, chosen: np.ndarray) -> np.ndarray:
    """(S, 7) per chosen sample: the expected pixel's distance to the target pixel (pixels of the frame
    the reader reads), the height error of what it finds (metres), the read goal's 3D error (metres), the
    map's largest cell probability, the 3D errors (metres) of the goal lifted from the reader's pixel
    at the true height and from the true pixel at the read height, and 1 where the start frame's reading
    is the one chosen (``goal_reader_frame="either"`` or ``goal_reader_fallback_peak``; of that choice,
    whose map the others are of)."""
    side = model.config.keypoint_image_size or model.config.image_size
    rows = []
    for batch in DataLoader(Subset(dataset, chosen.tolist()), batch_size=50, collate_fn=collate_samples):
        condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
        goal = batch["flow"][:, :, -1].mean(1)
        target = goal - model.goal_reader.offset  # what the reader looks for; it adds the offset back
        camera = model.start_camera(len(goal), tuple(batch["images"].shape[-2:]), None, goal)
        chosen_start = start_chosen(model.goal_reader, condition.goal_log_weights).float()
        weights = read_map(model.goal_reader, condition.goal_log_weights).exp()
        uv = peak_pixel(weights, model.config.goal_reader_peak)  # the pixel the reader lifts
        target_uv = project_to_image(target, *camera)[0]
        pixel = uv * side
        read = model.denormalise(condition.goal)
        found = read - model.goal_reader.offset  # what the reader found before the offset
        pixel_only = lift_to_plane(uv[:, None], *camera, target[:, 2:3])[:, 0]
        height_only = lift_to_plane(target_uv[:, None], *camera, found[:, 2:3])[:, 0]
        rows.append(torch.stack([
            (pixel - target_uv * side).norm(dim=-1),
            (read - goal)[:, 2].abs(),  # what it finds, plus the offset, minus the target plus the offset
            (read - goal).norm(dim=-1),
            weights.flatten(1).max(1).values,
            (pixel_only - target).norm(dim=-1),
            (height_only - target).norm(dim=-1),
            chosen_start], dim=1))
    return torch.cat(rows).numpy()


def marker_shown(dataset: FlowDataset, chosen: np.ndarray, demos: list[str], env_id: str) -> np.ndarray:
    """Per chosen sample: where the goal marker of ``env_id`` shows, "oldest" (in the oldest history frame),
    "start" (only in the start frame) or "neither"."""
    from goal_visibility import episode_files, goal_pixels, goal_segmentation_id

    with h5py.File(dataset.path) as f:
        episodes = f["episode"][()][dataset.indices][chosen]
        start = f["start_t"][()][dataset.indices][chosen]
        oldest = f["history_t"][()][dataset.indices][chosen, 0]
    files = episode_files(dataset, demos)
    goal_id = goal_segmentation_id(env_id)
    counts = {e: goal_pixels(files[int(e)], goal_id) for e in np.unique(episodes)}
    return np.array(["oldest" if counts[e][o] else "start" if counts[e][t] else "neither"
                     for e, o, t in zip(episodes, oldest, start, strict=True)])


def force_frame(model: RoboFlow4D, frame: str) -> None:
    """Make a ``goal_reader_frame="either"`` model's gate choose ``frame`` ("oldest" or "start") always."""
    if model.config.goal_reader_frame != "either":
        raise RoboFlow4DError(f"--force-frame is for a reader of either frame; this one reads "
                              f"goal_reader_frame={model.config.goal_reader_frame!r}")
    with torch.no_grad():
        model.goal_reader.gate.weight.zero_()
        model.goal_reader.gate.bias.fill_(100.0 if frame == "start" else -100.0)


def report(model_dir: str, flows: str, split: str, samples: int, seed: int, demos: list[str] | None = None,
           env_id: str = "PickCube-v1", frame: str | None = None) -> dict:
    model = RoboFlow4D.from_pretrained(model_dir).eval()
    if model.goal_reader is None:
        raise RoboFlow4DError(f"{model_dir} has no goal reader (goal_reader is off)")
    if frame:
        force_frame(model, frame)
    dataset = FlowDataset(flows, split)
    chosen = np.sort(np.random.default_rng(seed).permutation(len(dataset))[:samples])
    with h5py.File(dataset.path) as f:
        segments = f["segment"][()][dataset.indices][chosen]
    errors = reader_errors(model, dataset, chosen)
    groups = [("all", np.ones(len(chosen), dtype=bool))]
    groups += [(f"segment {s}", segments == s) for s in np.unique(segments)]
    if demos:
        shown = marker_shown(dataset, chosen, demos, env_id)
        labels = {"oldest": "marker in the oldest frame", "start": "marker in the start frame only",
                  "neither": "marker in neither"}
        groups += [(f"segment {s}, {label}", (segments == s) & (shown == where))
                   for s in np.unique(segments) for where, label in labels.items()]
    rows = []
    for name, keep in groups:
        if not keep.any():
            continue
        e = errors[keep]
        rows.append({"samples": name, "count": int(keep.sum()),
                     "pixel_error_px_median": float(np.median(e[:, 0])), "pixel_error_px_mean": float(e[:, 0].mean()),
                     "height_error_m": float(e[:, 1].mean()), "read_goal_error_m": float(e[:, 2].mean()),
                     "peak_probability": float(e[:, 3].mean()),
                     "pixel_only_error_m": float(e[:, 4].mean()), "height_only_error_m": float(e[:, 5].mean()),
                     "start_frame_chosen": float(e[:, 6].mean())})
    return {"model": model_dir, "flows": flows, "split": split, "seed": seed,
            "reader_frame": model.config.goal_reader_frame, "forced_frame": frame,
            "offset_m": list(model.config.goal_reader_offset),
            "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--flows", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--demos", nargs="+", default=None,
                        help="the demo folders of the flow file: group the samples by where the goal marker shows")
    parser.add_argument("--env-id", default="PickCube-v1", help="with --demos: the task whose goal marker to find")
    parser.add_argument("--force-frame", choices=("oldest", "start"), default=None,
                        help='goal_reader_frame="either": report the reading of this frame\'s reader, not the gate\'s')
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    result = report(args.model, args.flows, args.split, args.samples, args.seed, args.demos, args.env_id,
                    args.force_frame)
    print(f"{args.model} on {args.split} ({result['reader_frame']} frame)")
    print("| samples | count | pixel error, median / mean (px) | height error (cm) | read goal error (cm) | map peak | "
          "3D error of the pixel alone / the height alone (cm) | start frame's reading chosen |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in result["rows"]:
        print(f"| {r['samples']} | {r['count']} | {r['pixel_error_px_median']:.2f} / {r['pixel_error_px_mean']:.2f} | "
              f"{100 * r['height_error_m']:.2f} | {100 * r['read_goal_error_m']:.2f} | {r['peak_probability']:.3f} | "
              f"{100 * r['pixel_only_error_m']:.2f} / {100 * r['height_only_error_m']:.2f} | "
              f"{r['start_frame_chosen']:.2f} |")
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
