"""``roboflow4d eval-flow``: flow errors of a model beside two baselines, on the same samples.

- ``horizon_l2``: mean 3D distance between predicted and true point positions at the last keyframe (the
  atomic goal), metres: the paper's metric;
- ``ade``: the same distance averaged over all keyframes.

Baselines: ``static`` (every point stays where it is at the start frame) and ``mean_motion`` (the start
positions plus the training set's mean displacement per keyframe). Both use the true start positions, which
the model has to infer from the image: they are strong baselines for where the gripper is.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.roboflow4d import RoboFlow4D


def flow_errors(pred: torch.Tensor, true: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-sample errors of (B, N, K, 3) flows: horizon_l2 and ade, each (B,)."""
    dist = torch.linalg.norm(pred - true, dim=-1)  # (B, N, K)
    return {"horizon_l2": dist[..., -1].mean(-1), "ade": dist.mean((-1, -2))}


def sample_errors(model: RoboFlow4D, dataset: FlowDataset, mean_displacement: torch.Tensor, *,
                  steps: int | None = None, cfg_scale: float | None = None, batch_size: int = 32, seed: int = 0,
                  max_samples: int | None = None, progress: bool = True) -> tuple[dict[str, list], float]:
    """Each sample's errors, batch by batch, for the model and both baselines (``mean_displacement`` (K, 3):
    the training set's mean displacement per keyframe): {"model/horizon_l2": [(B,) per batch], ...}, and
    the seconds spent planning. Samples are taken in order, from a generator seeded with ``seed``."""
    loader = DataLoader(dataset, batch_size=batch_size, collate_fn=collate_samples, shuffle=False)
    g = torch.Generator().manual_seed(seed)
    errors: dict[str, list] = {}
    count, seconds = 0, 0.0
    for batch in tqdm(loader, desc="eval-flow", disable=not progress):
        if max_samples is not None:
            if count >= max_samples:
                break
            batch = {k: v[: max_samples - count] for k, v in batch.items()}  # exactly max_samples in all
        true = batch["flow"]
        start = time.perf_counter()
        pred = model.plan(batch["images"], batch["instruction"], batch["query_uv"], steps=steps,
                          cfg_scale=cfg_scale, generator=g)[:, 0]
        seconds += time.perf_counter() - start
        static = true[:, :, :1].expand_as(true)
        baselines = {"model": pred, "static": static}
        if mean_displacement is not None:
            baselines["mean_motion"] = static + mean_displacement
        for name, flow in baselines.items():
            for metric, values in flow_errors(flow, true).items():
                errors.setdefault(f"{name}/{metric}", []).append(values)
        count += len(true)
    return errors, seconds


def check_flow_settings(model: RoboFlow4D, dataset: FlowDataset, model_dir, flow_file) -> None:
    """Refuse a flow file made with other make-flows settings than the model's training file."""
    c = model.config
    ours = (c.num_points, c.num_keyframes, c.history, c.history_first_frame)
    theirs = (dataset.num_points, dataset.num_keyframes, dataset.history, dataset.first_frame)
    if ours != theirs:
        def describe(n, k, h, first):
            return f"N={n}, K={k}, history={h}{' from the first frame' if first else ''}"

        raise RoboFlow4DError(f"{flow_file} has {describe(*theirs)}; {model_dir} was trained on {describe(*ours)}: "
                              "evaluate it on a flow file made with its make-flows settings")


def evaluate_flow(model_dir: str | Path, flow_file: str | Path, *, split: str = "val", steps: int | None = None,
                  cfg_scale: float | None = None, batch_size: int = 32, seed: int = 0,
                  max_samples: int | None = None, progress: bool = True, readout: list[str] | None = None,
                  train_flows: str | Path | None = None) -> dict:
    """The model's flow errors on ``split`` of ``flow_file`` beside the static and mean-motion baselines. The
    mean motion is the training samples' mean displacement, from ``train_flows`` (default: ``flow_file``'s
    own training split; a sealed test file has none, and without ``train_flows`` that baseline is left out)."""
    model = RoboFlow4D.from_pretrained(model_dir, readout=readout)
    dataset = FlowDataset(flow_file, split)
    check_flow_settings(model, dataset, model_dir, flow_file)
    source = train_flows or (None if split == "test" else flow_file)
    mean_disp = None if source is None else FlowDataset(source, "train").stats["displacement_mean"]  # (K, 3)
    errors, seconds = sample_errors(model, dataset, mean_disp, steps=steps,
                                    cfg_scale=cfg_scale, batch_size=batch_size, seed=seed,
                                    max_samples=max_samples, progress=progress)
    count = sum(len(values) for values in errors["model/horizon_l2"])
    sums = {k: sum(values.sum().item() for values in batches) for k, batches in errors.items()}
    result = {k: v / count for k, v in sums.items()}
    summary = {
        "horizon_l2": result["model/horizon_l2"], "ade": result["model/ade"],
        "static": {"horizon_l2": result["static/horizon_l2"], "ade": result["static/ade"]},
        "mean_motion": None if mean_disp is None else {"horizon_l2": result["mean_motion/horizon_l2"],
                                                       "ade": result["mean_motion/ade"]},
        "mean_motion_from": None if source is None else str(source),
        "samples": count, "episodes": len(set(dataset._index["episode"][:count].tolist())), "split": split,
        "steps": steps or model.config.diffusion.sample_steps,
        "cfg_scale": model.config.diffusion.cfg_scale if cfg_scale is None else cfg_scale,
        "seconds_per_sample": seconds / max(count, 1), "seed": seed, "readout": readout or [],
    }
    return summary
