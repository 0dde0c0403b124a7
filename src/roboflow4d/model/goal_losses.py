"""The losses of a model that reads its goal (``goal_from_keypoints``), beside the diffusion's own.

- the goal's error (``diffusion.lambda_goal``), with the pointer's spread or assignment where set (see
  :mod:`roboflow4d.model.keypoints`);
- a goal reader's map cross-entropy to the goal's pixel, its height's own error, with
  ``goal_reader_frame="either"`` each reader's and the gate's (:mod:`roboflow4d.model.frame_choice`),
  and with ``goal_reader_start_height`` the start frame's glimpse head's height error;
- the reader's losses on goal views (``train-flow --goal-views``, :mod:`roboflow4d.data.goal_views`).

Each function takes the model whose parts it trains and returns its losses by name, so that
:meth:`~roboflow4d.model.roboflow4d.RoboFlow4D.loss` logs them and adds them up.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model import flow_space
from roboflow4d.model.encoders import resize_images
from roboflow4d.model.frame_choice import EitherReader, gate_loss
from roboflow4d.model.goal_reader import height_loss, pixel_loss
from roboflow4d.model.keypoints import HEIGHT_SCALE, goal_assignment_loss, pointer_spread

if TYPE_CHECKING:
    from roboflow4d.model.roboflow4d import Condition, RoboFlow4D


def reader_pixel(model: RoboFlow4D, target: torch.Tensor, camera: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """(B, 2, image fractions) the pixel a goal reader is trained to find for goals ``target`` (B, 3,
    normalised): the goal minus its offset, projected with ``camera``."""
    return flow_space.project_to_image(model.denormalise(target) - model.goal_reader.offset, *camera)[0]


def glimpse_shift(model: RoboFlow4D, b: int, generator: torch.Generator | None,
                  device: torch.device) -> torch.Tensor | None:
    """(B, 2, pixels) where a goal reader's glimpse is moved in training, uniformly within
    ``goal_reader_glimpse_jitter`` in x and y; None without it."""
    jitter = model.config.goal_reader_glimpse_jitter
    if not jitter:
        return None
    return (torch.rand(b, 2, generator=generator, device=device) * 2 - 1) * jitter


def goal_losses(model: RoboFlow4D, condition: Condition, goal: torch.Tensor, goal_target: torch.Tensor,
                goal_pixel: torch.Tensor | None, total: torch.Tensor, images: torch.Tensor | None = None,
                shift: torch.Tensor | None = None) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The goal's and a goal reader's losses of one batch: ``goal`` (B, 3) the goal read (or the goal
    head's), ``goal_target`` (B, 3) the true one, both normalised, ``goal_pixel`` (:func:`reader_pixel`
    of it; with a reader) -> the losses by name, and ``total`` with each added, weighted, in turn.
    ``images`` (B, n, 3, H, W) and the reader's glimpse ``shift`` (:func:`glimpse_shift`): for
    ``goal_reader_start_height`` (:func:`start_height_loss`)."""
    cfg = model.config.diffusion
    losses = {}
    either = isinstance(model.goal_reader, EitherReader)
    goals = condition.goal_candidates.unbind(1) if either else [goal]  # each reader's, or the one goal
    if cfg.lambda_goal > 0:
        losses["goal"] = sum((g - goal_target).square().sum(-1).mean() for g in goals)
        goal_term = losses["goal"]
        if cfg.goal_spread:
            losses["goal_spread"] = pointer_spread(condition.goal_log_weights, condition.goal_candidates).mean()
            goal_term = losses["goal"] = losses["goal"] + cfg.goal_spread * losses["goal_spread"]
        if cfg.goal_assign_sigma:  # replaces the goal's error by an assignment to the keypoints
            error, choice = goal_assignment_loss(condition.goal_log_weights, condition.goal_candidates,
                                                 goal_target, model.position_std, cfg.goal_assign_sigma)
            losses["goal_assigned"], losses["goal_choice"] = error.mean(), choice.mean()
            goal_term = losses["goal_assigned"] + losses["goal_choice"]
        total = total + cfg.lambda_goal * goal_term
    if model.goal_reader is None:
        return losses, total
    # the reader's map is told the goal's pixel in the frame it reads
    maps = condition.goal_log_weights.unbind(1) if either else [condition.goal_log_weights]
    losses["goal_pixel"] = sum(pixel_loss(m, goal_pixel).mean() for m in maps)
    total = total + cfg.lambda_goal_pixel * losses["goal_pixel"]
    if cfg.lambda_goal_height:
        losses["goal_height"] = sum(height_loss(g, goal_target, model.position_std).mean() for g in goals)
        total = total + cfg.lambda_goal_height * losses["goal_height"]
    if either:  # which reading the FlowDiT gets
        losses["goal_gate"] = gate_loss(model.goal_reader, condition.goal_log_weights, condition.goal_candidates,
                                        goal_target).mean()
        total = total + cfg.lambda_goal * losses["goal_gate"]
    if model.config.goal_reader_start_height:
        losses["goal_start_height"] = start_height_loss(model, images, goal_target, goal_pixel, shift,
                                                        condition.reader_context).mean()
        total = total + cfg.lambda_goal_height * losses["goal_start_height"]
    return losses, total


def start_height_loss(model: RoboFlow4D, images: torch.Tensor, goal_target: torch.Tensor, goal_pixel: torch.Tensor,
                      shift: torch.Tensor | None, context: torch.Tensor | None) -> torch.Tensor:
    """(B,) the squared height error (in units of HEIGHT_SCALE) of the start frame's glimpse head
    (``goal_reader_start_height``) read at the goal's pixel ``goal_pixel`` (B, 2; the camera is fixed, so
    the oldest frame's is the start frame's) of the start frames of ``images`` (B, n, 3, H, W), moved by
    ``shift`` (:func:`glimpse_shift`), with the reader's ``context`` where its heights read one
    (:func:`start_head_loss`)."""
    frame = resize_images(images[:, -1:], model.config.keypoint_image_size or model.config.image_size)[:, 0]
    return start_head_loss(model, frame, goal_target, goal_pixel, shift, context)


def start_head_loss(model: RoboFlow4D, frame: torch.Tensor, goal_target: torch.Tensor, goal_pixel: torch.Tensor,
                    shift: torch.Tensor | None, context: torch.Tensor | None) -> torch.Tensor:
    """(B,) the squared height error (in units of HEIGHT_SCALE) of the start frame's glimpse head read
    from ``frame`` (B, 3, h, w, the reader's size) at ``goal_pixel`` (B, 2, image fractions), moved by
    ``shift``: against the height that would lift that pixel to the goal ``goal_target`` (B, 3,
    normalised) minus the offset."""
    reader = model.goal_reader
    height = reader.glimpse_height(frame, goal_pixel[:, None], context if reader.height_context else None, shift,
                                   reader.start_height)[:, 0]
    z = model.denormalise(goal_target)[:, 2] - reader.offset[2]
    return (height - (z - reader.plane_z) / HEIGHT_SCALE).square()


def goal_view_losses(model: RoboFlow4D, batch: dict, context: torch.Tensor, goal_target: torch.Tensor,
                     generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """The goal reader's losses on goal views (see :mod:`roboflow4d.data.goal_views`): the frame it
    reads, rendered again with the goal marker elsewhere (``view_image`` (B, 3, H, W), the marker at
    ``view_marker`` (B, 3) instead of ``marker``), read with each sample's own ``context`` (B, 3C;
    :attr:`Condition.reader_context`). Where ``goal_follows_marker`` (B,) the sample's goal
    (``goal_target``, B, 3, normalised) moves with the marker; elsewhere it stays. -> ``view_pixel``
    (the map's cross-entropy) and ``view_height`` (with ``diffusion.lambda_goal_height``; and with
    ``goal_reader_start_views`` ``view_start_height``, the start frame's head's, :func:`start_head_loss`)
    or ``view_goal`` (the read goal's squared error), each a mean over the batch; and with carry views in
    the batch, ``start_view_height`` (:func:`start_view_loss`)."""
    if model.goal_reader is None or context is None:
        raise RoboFlow4DError("goal views train a goal reader: this model has none (goal_reader is off)")
    config = model.config
    image = batch["view_image"]
    b, image_hw = image.shape[0], tuple(image.shape[-2:])
    frame = resize_images(image[:, None], config.keypoint_image_size or config.image_size)[:, 0]
    moved = (batch["view_marker"] - batch["marker"]) * batch["goal_follows_marker"].to(image.dtype)[:, None]
    target = goal_target + moved / model.position_std
    camera = model.start_camera(b, image_hw, None, image)
    pixel = reader_pixel(model, target, camera)
    shift = glimpse_shift(model, b, generator, image.device)
    glimpse_at = pixel if config.goal_reader_glimpse_at_goal else None
    reading = model.goal_reader(model.keypoints.trunk(frame), frame, *camera, context, model.position_mean,
                                model.position_std, glimpse_at=glimpse_at, glimpse_shift=shift)
    losses = {"view_pixel": pixel_loss(reading.log_weights, pixel).mean()}
    if config.diffusion.lambda_goal_height:
        losses["view_height"] = height_loss(reading.goal, target, model.position_std).mean()
        if config.goal_reader_start_views:  # the start frame's head reads these heights too
            losses["view_start_height"] = start_head_loss(model, frame, target, pixel, shift, context).mean()
    else:
        losses["view_goal"] = (reading.goal - target).square().sum(-1).mean()
    if "start_view_image" in batch:
        losses["start_view_height"] = start_view_loss(model, batch, goal_target, camera, context, generator)
    return losses


def start_view_loss(model: RoboFlow4D, batch: dict, goal_target: torch.Tensor, camera: tuple, context: torch.Tensor,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """The start frame's glimpse head's squared height error (:func:`start_head_loss`) on carry views
    (``train-flow --start-views``: ``start_view_image`` (B, 3, H, W), a frame of the episode's last atomic
    task with the marker at ``start_view_marker`` (B, 3)), averaged over the samples whose goal follows
    the marker (``goal_follows_marker``): their goal moves with it. Another sample's goal, the cube say, is
    not where it was in that frame, so it adds nothing. ``camera``: the fixed camera's
    (:meth:`RoboFlow4D.start_camera`)."""
    if model.goal_reader is None or model.goal_reader.start_height is None:
        raise RoboFlow4DError("carry views train the start frame's glimpse head: set goal_reader_start_height=true")
    size = model.config.keypoint_image_size or model.config.image_size
    frame = resize_images(batch["start_view_image"][:, None], size)[:, 0]
    target = goal_target + (batch["start_view_marker"] - batch["marker"]) / model.position_std
    pixel = reader_pixel(model, target, camera)
    shift = glimpse_shift(model, len(frame), generator, frame.device)
    follows = batch["goal_follows_marker"].to(frame.dtype)
    errors = start_head_loss(model, frame, target, pixel, shift, context)
    return (errors * follows).sum() / follows.sum().clamp(min=1.0)


def goal_views_total(model: RoboFlow4D, views: dict[str, torch.Tensor]) -> torch.Tensor:
    """The weighted sum of :func:`goal_view_losses`' losses: each by its own loss's weight, all by
    ``diffusion.lambda_goal_views``."""
    cfg = model.config.diffusion
    weights = {"view_pixel": cfg.lambda_goal_pixel, "view_height": cfg.lambda_goal_height,
               "view_start_height": cfg.lambda_goal_height, "start_view_height": cfg.lambda_goal_height,
               "view_goal": cfg.lambda_goal}
    return cfg.lambda_goal_views * sum(weights[k] * v for k, v in views.items())
