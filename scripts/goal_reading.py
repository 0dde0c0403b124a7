"""Where a keypoint model's goal goes wrong on PickCube-v1's carries: in finding the goal sphere in the
image, or in its height; and how well a glimpse of the sphere alone tells that height.

The sphere's true centre comes from the demos: its pixels (segmentation, the task's ``goal_site``) are
back-projected with their depth at the frame that shows most of it. Those points lie on the sphere's
visible surface, whose mean is two thirds of a radius nearer the camera than the centre, along the view.

``--model DIR``: on the carries (``--segment``) whose goal is seen at the start frame, for each keypoint,
how far it lies from the sphere in the image (pixels, at the flow file's resolution) and in 3D, its height
error, and the mean weight the goal head's pointer gives it; and how far the goal read from the keypoints
is from the sample's goal (the mean of the gripper's points at the last keyframe, as the goal loss sees it).

``--probe``: every demo frame that shows at least ``--seen`` of the sphere's most (one in ``--every``)
gives a glimpse of ``--side`` pixels centred on the sphere's pixel centroid (moved by up to ``--jitter``
pixels, uniformly, as a keypoint's error would). An MLP shaped as a keypoint's glimpse head reads the
sphere's height from it and its pixel; the point where the ray meets that height is compared with the
sphere's centre, on the flow file's held-out episodes, beside a constant height (the training mean).

usage: python scripts/goal_reading.py --flows data/pick300_flows.h5 --demos data/PickCube-v1 data/PickCube-v1b
                                      [--model DIR] [--probe] [--out FILE.json]
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import torch
from goal_visibility import episode_files, goal_parser, goal_segmentation_id, visible_fractions
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.data.episodes import DEPTH_UNIT
from roboflow4d.data.geometry import backproject
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import write_json
from roboflow4d.model.encoders import point_crops
from roboflow4d.model.flow_space import normalised_intrinsic
from roboflow4d.model.keypoints import HEIGHT_SCALE, lift_to_plane
from roboflow4d.model.layers import mlp
from roboflow4d.model.roboflow4d import RoboFlow4D


def sphere_in_view(demo: Path, goal_id: int, radius: float) -> dict:
    """The goal sphere of one demo: its pixel centroid (u, v, pixels) and centre (world, metres) at the
    frame that shows most of it, and every frame's mask of it (T, H, W) and count of its pixels (T,)."""
    with h5py.File(demo) as f:
        mask = f["obs/segmentation"][()] == goal_id
        counts = mask.sum((1, 2))
        t = int(counts.argmax())
        if counts[t] == 0:
            raise RoboFlow4DError(f"{demo} never shows the goal sphere (segmentation id {goal_id})")
        depth = f["obs/depth"][t] * DEPTH_UNIT
        intrinsic, extrinsic = f["camera/intrinsic"][t], f["camera/extrinsic"][t]
    rows, cols = np.nonzero(mask[t])
    surface = backproject(rows, cols, depth[rows, cols], intrinsic, extrinsic).mean(0)
    eye = -extrinsic[:, :3].T @ extrinsic[:, 3]
    view = (surface - eye) / np.linalg.norm(surface - eye)
    return {"uv": np.array([cols.mean() + 0.5, rows.mean() + 0.5]),
            "centre": surface + 2 / 3 * radius * view,  # from the visible surface's mean to the centre
            "mask": mask, "counts": counts}


def keypoint_report(model_dir: str, dataset: FlowDataset, demos: list[str], goal_id: int, radius: float,
                    segment: int, seen: float) -> dict:
    """Per keypoint, on the seen carries: image and 3D distances to the sphere, height error, pointer
    weight; and the read goal's error (see the module's docstring)."""
    model = RoboFlow4D.from_pretrained(model_dir)
    if not model.config.goal_from_keypoints:
        raise RoboFlow4DError(f"{model_dir} reads no goal from keypoints (goal_from_keypoints is off)")
    at_start, _ = visible_fractions(dataset, demos, goal_id)
    with h5py.File(dataset.path) as f:
        episodes = f["episode"][()][dataset.indices]
        segments = f["segment"][()][dataset.indices]
        goals = f["flow"][()][dataset.indices][:, :, -1].mean(1)
    chosen = np.nonzero((segments == segment) & (at_start >= seen))[0]
    if not len(chosen):
        raise RoboFlow4DError(f"no samples of segment {segment} see the goal at their start frame")
    sphere = {e: sphere_in_view(path, goal_id, radius) for e, path in episode_files(dataset, demos).items()}
    pointer = []  # a goal reader (goal_reader) has no pointer: its weights are then left out
    hooks = [] if model.keypoint_goal is None else [
        model.keypoint_goal.pointer.register_forward_hook(lambda _m, _i, out: pointer.append(out.detach()))]
    points, pixels, read = [], [], []
    for batch in DataLoader(Subset(dataset, chosen.tolist()), batch_size=32, collate_fn=collate_samples):
        p, uv = model.locate_keypoints(batch["images"])
        points.append(p)
        pixels.append(uv)
        read.append(model.read_goal(batch["images"], batch["instruction"], batch["query_uv"]))
    for hook in hooks:
        hook.remove()
    points, pixels, read = (torch.cat(x).numpy() for x in (points, pixels, read))
    k = points.shape[1]
    weights = torch.softmax(torch.cat(pointer)[:, :k], -1).numpy() if pointer else None
    centre = np.stack([sphere[int(e)]["centre"] for e in episodes[chosen]])
    uv = np.stack([sphere[int(e)]["uv"] for e in episodes[chosen]])
    image = np.linalg.norm(pixels - uv[:, None], axis=-1)
    nearest = image.argmin(1)
    rows = np.arange(len(chosen))
    return {"segment": segment, "samples": int(len(chosen)),
            "keypoint_to_sphere_px_median": np.median(image, 0).tolist(),
            "keypoint_to_sphere_3d_m_median": np.median(np.linalg.norm(points - centre[:, None], axis=-1), 0).tolist(),
            "keypoint_height_error_m_median": np.median(np.abs(points[..., 2] - centre[:, None, 2]), 0).tolist(),
            "pointer_weight_mean": None if weights is None else weights.mean(0).tolist(),
            "nearest_in_image_px_median": float(np.median(image[rows, nearest])),
            "nearest_in_image_height_error_m_median": float(np.median(np.abs(points[rows, nearest, 2] - centre[:, 2]))),
            "pointer_weight_on_nearest_mean": None if weights is None else float(weights[rows, nearest].mean()),
            "read_goal_error_m": float(np.linalg.norm(read - goals[chosen], axis=-1).mean()),
            "goal_above_sphere_m_mean": (goals[chosen] - centre).mean(0).tolist()}


def _weight(weight: float | None) -> str:
    return "-" if weight is None else f"{weight:.2f}"  # a goal reader has no pointer


def goal_radius(env_id: str) -> float:
    """The radius of the task's goal sphere (PickCube draws it with its success threshold)."""
    from roboflow4d.envs.maniskill import make_env

    env = make_env(env_id, render=False)
    try:
        radius = getattr(env.unwrapped, "goal_thresh", None)
    finally:
        env.close()
    if radius is None:
        raise RoboFlow4DError(f"{env_id} has no goal_thresh: this script measures PickCube's goal sphere")
    return float(radius)


def glimpse_probe(flows: str, demos: list[str], goal_id: int, radius: float, side: int, seen: float, every: int,
                  jitter: float, steps: int, seed: int) -> dict:
    """Train an MLP shaped as a keypoint's glimpse head to read the sphere's height from a glimpse centred
    on it (see the module's docstring): 3D errors on the flow file's held-out and training episodes."""
    held_out = {path: split == "val" for split in ("train", "val")
                for path in episode_files(FlowDataset(flows, split), demos).values()}
    folders = [Path(d) for d in demos]
    frames, uvs, centres, split, camera = [], [], [], [], None
    for demo in sorted(held_out, key=lambda path: (folders.index(path.parent), path.name)):
        sphere = sphere_in_view(demo, goal_id, radius)
        with h5py.File(demo) as f:
            rgb = f["obs/rgb"][()]
            if camera is None:  # training requires one fixed camera for keypoints: the first demo's
                camera = f["camera/intrinsic"][0], f["camera/extrinsic"][0], rgb.shape[1:3]
        for t in np.nonzero(sphere["counts"] >= seen * sphere["counts"].max())[0][::every]:
            ys, xs = np.nonzero(sphere["mask"][t])
            frames.append(rgb[t])
            uvs.append((xs.mean() + 0.5, ys.mean() + 0.5))
            centres.append(sphere["centre"])
            split.append(held_out[demo])
    generator = torch.Generator().manual_seed(seed)
    image = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255
    uv = torch.tensor(np.array(uvs), dtype=torch.float32)
    uv = uv + (torch.rand(uv.shape, generator=generator) * 2 - 1) * jitter
    centre = torch.tensor(np.array(centres), dtype=torch.float32)
    is_val = torch.tensor(split)
    h, w = camera[2]
    fractions = uv / torch.tensor([w, h], dtype=torch.float32)
    intrinsic = normalised_intrinsic(torch.tensor(camera[0])[None], (h, w))
    extrinsic = torch.tensor(camera[1])[None]

    def lift(index: torch.Tensor, height: torch.Tensor) -> torch.Tensor:
        n = len(index)
        return lift_to_plane(fractions[index][:, None], intrinsic.expand(n, 3, 3), extrinsic.expand(n, 3, 4),
                             height[:, None])[:, 0]

    features = torch.cat([point_crops(image, uv[:, None], side)[:, 0], fractions * 2 - 1], dim=-1)
    torch.manual_seed(seed)
    head = mlp(features.shape[1], 64, 1)
    optimiser = torch.optim.AdamW(head.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, 1e-3, total_steps=steps, pct_start=0.05)
    training = torch.nonzero(~is_val)[:, 0]
    target = (centre[:, 2] - centre[training, 2].mean()) / HEIGHT_SCALE
    for _ in tqdm(range(steps), desc="glimpse probe"):
        batch = training[torch.randint(len(training), (16,), generator=generator)]
        loss = (head(features[batch]).squeeze(-1) - target[batch]).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    out = {"side": side, "jitter_px": jitter, "steps": steps, "seed": seed, "frames": int(len(frames)),
           "val_frames": int(is_val.sum())}
    with torch.no_grad():
        for name, keep in (("train", ~is_val), ("val", is_val)):
            index = torch.nonzero(keep)[:, 0]
            height = head(features[index]).squeeze(-1) * HEIGHT_SCALE + centre[training, 2].mean()
            out[f"{name}_error_m"] = float((lift(index, height) - centre[index]).norm(dim=-1).mean())
        index = torch.nonzero(is_val)[:, 0]
        constant = centre[training, 2].mean().expand(len(index))
        out["val_error_m_constant_height"] = float((lift(index, constant) - centre[index]).norm(dim=-1).mean())
    return out


def main() -> None:
    parser = goal_parser(__doc__.splitlines()[0])
    parser.add_argument("--segment", type=int, default=1, help="the atomic task that ends at the sphere")
    parser.add_argument("--probe", action="store_true")
    parser.add_argument("--side", type=int, default=15)
    parser.add_argument("--every", type=int, default=3)
    parser.add_argument("--jitter", type=float, nargs="+", default=[0.0, 1.5])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not (args.model or args.probe):
        parser.error("give --model DIR, --probe, or both")
    torch.manual_seed(args.seed)
    radius = goal_radius(args.env_id)
    goal_id = goal_segmentation_id(args.env_id)
    result = {"flows": args.flows, "demos": args.demos, "goal_radius_m": radius}
    if args.model:
        report = keypoint_report(args.model, FlowDataset(args.flows, args.split), args.demos, goal_id, radius,
                                 args.segment, args.seen)
        result.update(model=args.model, split=args.split, keypoints=report)
        print(f"{report['samples']} samples of segment {args.segment} that see the goal at the start")
        print("| keypoint | to the sphere in the image (px) | in 3D (cm) | height error (cm) | pointer weight |")
        print("| --- | --- | --- | --- | --- |")
        weights = report["pointer_weight_mean"] or [None] * len(report["keypoint_to_sphere_px_median"])
        for i, (px, d3, dz, wt) in enumerate(zip(report["keypoint_to_sphere_px_median"],
                                                 report["keypoint_to_sphere_3d_m_median"],
                                                 report["keypoint_height_error_m_median"], weights, strict=True)):
            print(f"| {i} | {px:.1f} | {100 * d3:.1f} | {100 * dz:.1f} | {_weight(wt)} |")
        print(f"nearest keypoint in the image: {report['nearest_in_image_px_median']:.2f} px, height error "
              f"{100 * report['nearest_in_image_height_error_m_median']:.1f} cm, pointer weight "
              f"{_weight(report['pointer_weight_on_nearest_mean'])}; read goal "
              f"{100 * report['read_goal_error_m']:.2f} cm off")
    if args.probe:
        result["probe"] = [glimpse_probe(args.flows, args.demos, goal_id, radius, args.side, args.seen, args.every,
                                         jitter, args.steps, args.seed) for jitter in args.jitter]
        print("| glimpse jitter (px) | frames (held out) | held-out 3D error (cm) | training (cm) "
              "| constant height (cm) |")
        print("| --- | --- | --- | --- | --- |")
        for p in result["probe"]:
            print(f"| {p['jitter_px']} | {p['frames']} ({p['val_frames']}) | {100 * p['val_error_m']:.2f} | "
                  f"{100 * p['train_error_m']:.2f} | {100 * p['val_error_m_constant_height']:.2f} |")
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
