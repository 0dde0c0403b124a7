"""How well the goal's height can be read from a glimpse of the frame a goal reader reads, and how much a
jittered glimpse centre in training helps it generalise to new episodes.

For each sample of one atomic task (``--segment``; on PickCube 1 is the carry) the glimpse is taken where
the reader is trained to look: the goal (the mean of the gripper's points at the last keyframe) minus the
reader's offset, projected with the training camera, in the frame the reader reads, at its size
(``--model``: a ``goal_reader`` model whose frame, camera and offset are used; its weights are not). A
small head (``--head mlp``: the reader's glimpse head's shape, the pixels and the pixel; ``conv``: two
convolutions and a mean over the glimpse, then the pixel) is trained alone on the training split's
samples, with the height as its loss, its centre moved in training by up to ``J`` pixels uniformly in x
and y for each ``--jitter J``; each is then measured on the held-out split at the exact pixel and with
1.5 px of jitter (about the reader's own pixel error on the carry).

With ``--target offset`` the head instead reads the way from its glimpse's centre to the pixel looked for
(trained on glimpses moved by up to J px; ``--head conv``: a convolutional map over a ``--side`` px glimpse
whose expected cell is the way, the same for every place of the glimpse), and each sample's pixel is moved
from where the model's reader finds it by what the head reads there, three times: whether a glimpse can
correct the reader's pixel.

usage: python scripts/glimpse_probe.py --model DIR --flows FILE.h5 [--segment 1] [--jitter 0 2 4]
                                       [--head mlp] [--target height] [--side 0] [--steps 3000] [--every 2]
                                       [--out FILE.json]
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import write_json
from roboflow4d.model.flow_space import project_to_image
from roboflow4d.model.frame_choice import read_map
from roboflow4d.model.goal_reader import glimpse_inputs, peak_pixel
from roboflow4d.model.keypoints import HEIGHT_SCALE
from roboflow4d.model.layers import mlp
from roboflow4d.model.roboflow4d import RoboFlow4D


@torch.inference_mode()
def reader_glimpse_data(model: RoboFlow4D, flows: str, split: str, segment: int, every: int,
                        read: bool = False) -> tuple[torch.Tensor, ...]:
    """One in ``every`` sample of ``segment`` in a split: the reader's frames (S, 3, h, w, half precision),
    the pixels it looks for (S, 2, image fractions), their heights above the plane (S, HEIGHT_SCALE) and,
    with ``read``, the pixels the model's reader finds (S, 2, image fractions: its map's expected pixel)."""
    dataset = FlowDataset(flows, split)
    with h5py.File(dataset.path) as f:
        segments = f["segment"][()][dataset.indices]
    chosen = np.arange(0, len(dataset), every)
    chosen = chosen[segments[chosen] == segment]
    if not len(chosen):
        raise RoboFlow4DError(f"{flows} has no samples of segment {segment} in its {split} split")
    index = 0 if model.config.goal_reader_frame == "start" else 1  # "both", "either": the oldest frame
    frames, pixels, heights, found = [], [], [], []
    for batch in DataLoader(Subset(dataset, chosen.tolist()), batch_size=64, collate_fn=collate_samples):
        target = batch["flow"][:, :, -1].mean(1) - model.goal_reader.offset
        camera = model.start_camera(len(target), tuple(batch["images"].shape[-2:]), None, target)
        frames.append(model.keypoint_frame(batch["images"])[:, index].half())
        pixels.append(project_to_image(target, *camera)[0])
        heights.append((target[:, 2] - model.config.keypoint_plane_z) / HEIGHT_SCALE)
        if read:
            log_weights = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal_log_weights
            found.append(peak_pixel(read_map(model.goal_reader, log_weights).exp(), model.config.goal_reader_peak))
    data = (torch.cat(frames), torch.cat(pixels), torch.cat(heights))
    return (*data, torch.cat(found)) if read else data


def glimpses(frames: torch.Tensor, uv: torch.Tensor, side: int, jitter: float,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The glimpses (S, 3 side^2) about ``uv`` moved by up to ``jitter`` pixels, and the pixels (S, 2) in
    [-1, 1] (unmoved, as the reader gives them)."""
    shift = (torch.rand(uv.shape, generator=generator) * 2 - 1) * jitter if jitter else None
    crops, position = glimpse_inputs(frames.float(), uv[:, None], side, shift)
    return crops[:, 0], position[:, 0]


class ConvHead(nn.Module):
    """Two 3x3 convolutions and a mean over the glimpse, then an MLP with the pixel."""

    def __init__(self, side: int, hidden: int = 64):
        super().__init__()
        self.side = side
        self.net = nn.Sequential(nn.Conv2d(3, 32, 3, padding=1), nn.GELU(), nn.Conv2d(32, 32, 3, padding=1),
                                 nn.GELU(), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = mlp(32 + 2, hidden, 1)

    def forward(self, glimpse: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.net(glimpse.view(-1, 3, self.side, self.side)), uv], -1)).squeeze(-1)


class MlpHead(nn.Module):
    """The reader's glimpse head's shape: an MLP of the glimpse's pixels and the pixel (``out`` numbers)."""

    def __init__(self, side: int, hidden: int = 64, out: int = 1):
        super().__init__()
        self.head = mlp(3 * side ** 2 + 2, hidden, out)

    def forward(self, glimpse: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([glimpse, uv], -1)).squeeze(-1)


def probe(train: tuple, val: tuple, side: int, head_kind: str, jitter: float, steps: int, seed: int) -> dict:
    """Train one head with ``jitter`` and measure it: mean and median absolute height errors, metres."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    head = ConvHead(side) if head_kind == "conv" else MlpHead(side)
    optimiser = torch.optim.AdamW(head.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, 1e-3, total_steps=steps, pct_start=0.05)
    frames, uv, height = train
    for _ in tqdm(range(steps), desc=f"{head_kind} head, jitter {jitter:g} px"):
        batch = torch.randint(len(frames), (16,), generator=generator)
        loss = (head(*glimpses(frames[batch], uv[batch], side, jitter, generator)) - height[batch]).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()

    @torch.no_grad()
    def errors(data: tuple, at_jitter: float) -> torch.Tensor:
        frames, uv, height = data
        shift = torch.Generator().manual_seed(seed + 1)
        return (head(*glimpses(frames, uv, side, at_jitter, shift)) - height).abs() * HEIGHT_SCALE

    held_out, jittered, training = errors(val, 0.0), errors(val, 1.5), errors(train, 0.0)
    return {"head": head_kind, "jitter_px": jitter, "val_mean_m": float(held_out.mean()),
            "val_median_m": float(held_out.median()), "val_jitter_1_5px_mean_m": float(jittered.mean()),
            "train_mean_m": float(training.mean())}


class PointerHead(nn.Module):
    """Three 3x3 convolutions to one map over the glimpse, whose spatial softmax's expected cell, less the
    glimpse's centre, is the way to the pixel (pixels): it reads every place of the glimpse alike."""

    def __init__(self, side: int, hidden: int = 32):
        super().__init__()
        self.side = side
        self.net = nn.Sequential(nn.Conv2d(3, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, hidden, 3, padding=2, dilation=2), nn.GELU(),
                                 nn.Conv2d(hidden, 1, 3, padding=1))
        cells = torch.arange(side, dtype=torch.float32) - (side - 1) / 2
        self.register_buffer("cells", torch.stack(torch.meshgrid(cells, cells, indexing="xy"), -1).view(-1, 2))

    def forward(self, glimpse: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        logits = self.net(glimpse.view(-1, 3, self.side, self.side)).flatten(1)
        return torch.softmax(logits, -1) @ self.cells


def probe_offset(train: tuple, val: tuple, side: int, head_kind: str, jitter: float, steps: int, seed: int,
                 passes: int = 3) -> dict:
    """Train a head (``head_kind``: "mlp" or "conv", :class:`PointerHead`) to point from a glimpse's
    centre to the pixel looked for (the glimpse taken up to
    ``jitter`` px from it, uniformly in x and y; the target is the shift undone, in pixels), then move each
    held-out (and training) sample's pixel from where the model's reader finds it by what the head reads
    there, ``passes`` times: the mean and median pixel error (px) before and after each pass."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    head = PointerHead(side) if head_kind == "conv" else MlpHead(side, out=2)
    optimiser = torch.optim.AdamW(head.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, 1e-3, total_steps=steps, pct_start=0.05)
    frames, uv = train[0], train[1]
    size = uv.new_tensor(frames.shape[-1:-3:-1])  # (w, h) pixels
    for _ in tqdm(range(steps), desc=f"offset head, jitter {jitter:g} px"):
        batch = torch.randint(len(frames), (16,), generator=generator)
        shift = (torch.rand(len(batch), 2, generator=generator) * 2 - 1) * jitter
        crops, position = glimpse_inputs(frames[batch].float(), (uv[batch] + shift / size)[:, None], side)
        loss = (head(crops[:, 0], position[:, 0]) + shift).square().sum(-1).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()

    @torch.no_grad()
    def refined(data: tuple) -> list[torch.Tensor]:
        frames, target, found = data[0], data[1], data[3]
        errors, at = [], found
        for _ in range(passes + 1):
            errors.append(((at - target) * size).norm(dim=-1))
            crops, position = glimpse_inputs(frames.float(), at[:, None], side)
            at = at + head(crops[:, 0], position[:, 0]) / size
        return errors

    row = {"head": f"{head_kind} offset", "jitter_px": jitter, "side": side}
    for name, data in (("val", val), ("train", train)):
        for k, e in enumerate(refined(data)):
            row[f"{name}_pass{k}_mean_px"], row[f"{name}_pass{k}_median_px"] = float(e.mean()), float(e.median())
            row[f"{name}_pass{k}_over_5px"] = float((e > 5).float().mean())
    return row


def print_offset_rows(rows: list[dict]) -> None:
    """:func:`probe_offset`'s rows as a markdown table: per training jitter and split, the pixel error
    before and after each pass."""
    print("| training jitter (px) | split | the reader's pixel error, mean / median (px) | after 1 pass | 2 | 3 |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        for name in ("val", "train"):
            cells = " | ".join(f"{r[f'{name}_pass{k}_mean_px']:.2f} / {r[f'{name}_pass{k}_median_px']:.2f}"
                               f" ({100 * r[f'{name}_pass{k}_over_5px']:.0f}% > 5 px)" for k in range(4))
            print(f"| {r['jitter_px']:g} | {name} | {cells} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a goal_reader model: its frame, camera and offset")
    parser.add_argument("--flows", required=True)
    parser.add_argument("--segment", type=int, default=1)
    parser.add_argument("--jitter", type=float, nargs="+", default=[0.0, 2.0, 4.0])
    parser.add_argument("--head", choices=("mlp", "conv"), default="mlp")
    parser.add_argument("--target", choices=("height", "offset"), default="height",
                        help="what the head reads: the height, or the way from the glimpse's centre to the pixel")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--side", type=int, default=0, help="offset heads' glimpse side (0: the model's)")
    parser.add_argument("--every", type=int, default=2, help="one in this many training samples")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    model = RoboFlow4D.from_pretrained(args.model).eval()
    if model.goal_reader is None:
        raise RoboFlow4DError(f"{args.model} has no goal reader (goal_reader is off): its frame and offset are used")
    torch.set_num_threads(2)
    offset = args.target == "offset"
    train = reader_glimpse_data(model, args.flows, "train", args.segment, args.every, read=offset)
    val = reader_glimpse_data(model, args.flows, "val", args.segment, 1, read=offset)
    side = model.config.keypoint_glimpse
    if offset:
        side = args.side or side
        rows = [probe_offset(train, val, side, args.head, j, args.steps, args.seed) for j in args.jitter]
        print(f"segment {args.segment}: {len(train[0])} training samples, {len(val[0])} held out; {side} px glimpses")
        print_offset_rows(rows)
        if args.out:
            write_json(args.out, {"model": args.model, "flows": args.flows, "segment": args.segment,
                                  "target": "offset", "steps": args.steps, "every": args.every, "seed": args.seed,
                                  "train_samples": len(train[0]), "val_samples": len(val[0]), "rows": rows})
        return
    rows = [probe(train, val, side, args.head, j, args.steps, args.seed) for j in args.jitter]
    print(f"segment {args.segment}: {len(train[0])} training samples, {len(val[0])} held out; {side} px glimpses")
    print("| head | training jitter (px) | held out, mean / median (cm) | held out, 1.5 px off (cm) | training (cm) |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['head']} | {r['jitter_px']:g} | {100 * r['val_mean_m']:.2f} / {100 * r['val_median_m']:.2f} | "
              f"{100 * r['val_jitter_1_5px_mean_m']:.2f} | {100 * r['train_mean_m']:.2f} |")
    if args.out:
        write_json(args.out, {"model": args.model, "flows": args.flows, "segment": args.segment, "steps": args.steps,
                              "every": args.every, "seed": args.seed, "train_samples": len(train[0]),
                              "val_samples": len(val[0]), "rows": rows})


if __name__ == "__main__":
    main()
