"""``roboflow4d train-flow``: train the world model on a flow file (the loop lives in :mod:`roboflow4d.training`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import to_jsonable, write_json
from roboflow4d.model.config import ModelConfig
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.training import TrainConfig, fit

__all__ = ["TrainConfig", "teacher_statistics", "train_flow"]


def teacher_statistics(dataset: FlowDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of the teacher features over the training split's episodes (all frames)."""
    import h5py

    with h5py.File(dataset.path) as f:
        episodes = np.unique(f["episode"][()][dataset.indices])
        feats = np.concatenate([f[f"episodes/{e}/teacher"][()] for e in episodes])
    return torch.from_numpy(feats.mean(0)), torch.from_numpy(feats.std(0))


def train_flow(flow_file: str | Path, out: str | Path, model_config: ModelConfig, config: TrainConfig,
               *, progress: bool = True, stop_after: int | None = None) -> Path:
    """Train (or resume) into ``out``; returns the model folder. ``stop_after`` ends early (for tests)."""
    out = Path(out)
    train_set, val_set = FlowDataset(flow_file, "train"), FlowDataset(flow_file, "val")
    # The data decides N, K, n and the teacher's width; the preset decides everything else.
    model_config = model_config.replace(num_points=train_set.num_points, num_keyframes=train_set.num_keyframes,
                                        history=train_set.history, teacher_dim=train_set.teacher_dim)
    saved = out / "train_config.json"
    run = {"model": dataclasses.asdict(model_config), "train": dataclasses.asdict(config),
           "flows": str(flow_file)}
    if saved.exists() and json.loads(saved.read_text())["model"] != to_jsonable(run["model"]):
        raise RoboFlow4DError(f"{out} holds a run with another model config: use another --out")
    write_json(saved, run)
    torch.manual_seed(config.seed)
    model = RoboFlow4D(model_config)
    stats = train_set.stats
    model.set_statistics(stats["position_mean"], stats["position_std"], *teacher_statistics(train_set))
    return fit(model, train_set, val_set, out, config, desc="train-flow", progress=progress,
               stop_after=stop_after)
