"""``roboflow4d train-flow``: train the world model on a flow file (the loop lives in :mod:`roboflow4d.training`)."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
import torch

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.data.goal_views import GoalViewDataset
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import output_folder
from roboflow4d.model.config import ModelConfig
from roboflow4d.model.encoders import check_told_apart, readable_instruction, report_cut
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.training import TrainConfig, fit, record_run

__all__ = ["TrainConfig", "camera_space_statistics", "teacher_statistics", "train_flow"]


def teacher_statistics(dataset: FlowDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of the teacher features over the training split's episodes (all frames)."""
    import h5py

    with h5py.File(dataset.path) as f:
        episodes = np.unique(f["episode"][()][dataset.indices])
        feats = np.concatenate([f[f"episodes/{e}/teacher"][()] for e in episodes])
    return torch.from_numpy(feats.mean(0)), torch.from_numpy(feats.std(0))


def training_camera(dataset: FlowDataset) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """The one camera of the training split's episodes: pixel intrinsics, extrinsics and image size.
    Camera-space training and table keypoints need a fixed camera; a file with several is refused."""
    import h5py

    with h5py.File(dataset.path) as f:
        episodes = np.unique(f["episode"][()][dataset.indices])
        intrinsic = np.concatenate([f[f"episodes/{e}/intrinsic"][()] for e in episodes])
        extrinsic = np.concatenate([f[f"episodes/{e}/extrinsic"][()] for e in episodes])
        image_hw = tuple(f[f"episodes/{episodes[0]}/rgb"].shape[1:3])
    spread = max(np.ptp(intrinsic, 0).max() / max(abs(intrinsic[0, 0, 0]), 1e-9), np.ptp(extrinsic, 0).max())
    if spread > 1e-4:
        raise RoboFlow4DError(f"{dataset.path}: the camera moves between frames (relative spread {spread:.2g}); "
                              "flow_space 'camera' and a goal's keypoints need one fixed camera: train with "
                              "`--set flow_space=world` and no goal")
    return intrinsic[0], extrinsic[0], image_hw


def normalised_training_camera(dataset: FlowDataset) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
    """:func:`training_camera` as the model keeps it: normalised intrinsics, extrinsics, and the image size."""
    from roboflow4d.model.flow_space import normalised_intrinsic

    intrinsic, extrinsic, image_hw = training_camera(dataset)
    return normalised_intrinsic(torch.from_numpy(intrinsic), image_hw), torch.from_numpy(extrinsic), image_hw


def camera_space_statistics(dataset: FlowDataset) -> dict[str, torch.Tensor]:
    """Normalisation of a ``camera``-space model, from the training split: the training camera
    (normalised intrinsics, extrinsics), the mean start pixel (image fractions), and the mean and std of
    (u - u_q, v - v_q, log z) over all points and keyframes."""
    import h5py

    from roboflow4d.model.flow_space import image_fractions, world_to_camera_space

    k, extrinsic, image_hw = normalised_training_camera(dataset)
    with h5py.File(dataset.path) as f:
        flow = torch.from_numpy(f["flow"][()][dataset.indices])
        query_uv = torch.from_numpy(f["query_uv"][()][dataset.indices])
    reference = image_fractions(query_uv, image_hw)
    b = len(flow)
    x = world_to_camera_space(flow, reference, k.expand(b, 3, 3), extrinsic.expand(b, 3, 4))
    x = x.reshape(-1, 3)
    return {"intrinsic": k, "extrinsic": extrinsic, "reference_uv": reference.reshape(-1, 2).mean(0),
            "mean": x.mean(0), "std": x.std(0).clamp_min(1e-6)}


def train_flow(flow_file: str | Path, out: str | Path, model_config: ModelConfig, config: TrainConfig,
               *, goal_views: str | Path | None = None, start_views: str | Path | None = None,
               progress: bool = True, stop_after: int | None = None) -> Path:
    """Train (or resume) into ``out``; returns the model folder. ``goal_views``: a file of
    ``roboflow4d goal-views`` whose views of the training episodes the goal reader also learns from
    (:mod:`roboflow4d.data.goal_views`); ``start_views``: one of ``goal-views --frame carry``, whose
    views the start frame's glimpse head (``goal.reader.start_head``) also learns from. ``stop_after``
    ends early (for tests)."""
    reader = model_config.goal.reader if model_config.goal is not None else None
    if goal_views is not None and reader is None:
        raise RoboFlow4DError("--goal-views trains a goal reader: use --preset pick-goal, or set goal.reader")
    if start_views is not None and (goal_views is None or not reader.start_head):
        raise RoboFlow4DError("--start-views trains the start frame's glimpse head beside the goal views: it needs "
                              "--goal-views and goal.reader.start_head=true (--preset pick-goal has both)")
    train_set = (FlowDataset(flow_file, "train") if goal_views is None
                 else GoalViewDataset(flow_file, goal_views, "train", start_views))
    instructions = train_set.instructions()
    # before anything is written: a model of this config could not tell these tasks apart
    read = functools.cache(lambda text: readable_instruction(model_config, text))  # a tokenizer load per call
    check_told_apart(instructions, read, "world model")
    report_cut(instructions, read, "world model")
    out = output_folder(out)
    saved = out / "train_config.json"
    views = {"goal_views": _path_or_none(goal_views), "start_views": _path_or_none(start_views)}
    if saved.exists():
        before = json.loads(saved.read_text())
        if any(before.get(key) != path for key, path in views.items()):
            raise RoboFlow4DError(f"{out} holds a run trained with other goal views: resume it with its own "
                                  "--goal-views and --start-views, or use another --out")
    val_set = FlowDataset(flow_file, "val")
    # The data decides N, K, n and the teacher's width; the preset decides everything else.
    model_config = model_config.replace(num_points=train_set.num_points, num_keyframes=train_set.num_keyframes,
                                        history=train_set.history, history_first_frame=train_set.first_frame,
                                        teacher_dim=train_set.teacher_dim)
    run = {"model": dataclasses.asdict(model_config), "train": dataclasses.asdict(config),
           "flows": str(flow_file), **views}
    record_run(out, run, "model", config)
    torch.manual_seed(config.seed)
    model = RoboFlow4D(model_config)
    model.trained_on = {"instructions": instructions}
    stats = train_set.stats
    mean, std = stats["position_mean"], stats["position_std"]
    if model_config.flow_space == "camera":
        camera = camera_space_statistics(train_set)
        model.set_camera(camera["intrinsic"], camera["extrinsic"], camera["reference_uv"])
        mean, std = camera["mean"], camera["std"]
    elif model_config.uses_camera:  # table keypoints: the camera, not camera-space statistics
        intrinsic, extrinsic, _ = normalised_training_camera(train_set)
        model.set_camera(intrinsic, extrinsic, torch.full((2,), 0.5))
    model.set_statistics(mean, std, *teacher_statistics(train_set))
    return fit(model, train_set, val_set, out, config, desc="train-flow", progress=progress,
               stop_after=stop_after)


def _path_or_none(path: str | Path | None) -> str | None:
    return None if path is None else str(path)
