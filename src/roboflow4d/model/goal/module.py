"""The goal module as the world model uses it: what it adds to the encoding, and its losses.

:class:`Goal` holds the keypoint net and the pointer or the reader. The world model calls it at three
places, and nowhere else: :meth:`Goal.draw` in training, before encoding (what the goal is trained with:
goals given to the FlowDiT, where the reader's glimpse is taken); :meth:`Goal.encode` inside the encoding
(memory tokens and a condition term); :meth:`Goal.losses` and :meth:`Goal.view_losses` beside the
diffusion's own.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torch import nn

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model import flow_space
from roboflow4d.model.encoders import resize_images
from roboflow4d.model.goal.config import GoalConfig, ReadoutConfig
from roboflow4d.model.goal.keypoints import HEIGHT_SCALE, GivenGoal, GoalReading, KeypointGoal, TableKeypoints
from roboflow4d.model.goal.reader import GoalReader, height_loss, pixel_loss, read_oldest_or_start

Camera = tuple[torch.Tensor, torch.Tensor]  # normalised intrinsics (B, 3, 3), world -> camera extrinsics (B, 3, 4)


class GoalDraw(NamedTuple):
    """What a training batch's goal is trained with (:meth:`Goal.draw`)."""
    given: torch.Tensor | GivenGoal | None  # goals the FlowDiT is given in place of the ones read (NaN: read)
    pixel: torch.Tensor | None  # (B, 2, image fractions) where the reader is to find the goal
    shift: torch.Tensor | None  # (B, 2, pixels) how far the reader's glimpse is moved


def snap_to_goal(plans: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``plans`` (B, S, N, K, 3) bent onto ``goal`` (B, 3): keyframe k of K moved by k / (K - 1) of the
    offset that puts the points' centroid at the last keyframe on the goal. The first keyframe (where the
    points are now) stays, each keyframe moves rigidly, and a plan that ends at its goal is unchanged."""
    k = plans.shape[-2]
    weights = torch.arange(k, dtype=plans.dtype, device=plans.device) / max(k - 1, 1)
    offset = goal[:, None].to(plans.dtype) - plans[:, :, :, -1].mean(2)  # (B, S, 3)
    return plans + weights[:, None] * offset[:, :, None, None]


class GoalEncoding(NamedTuple):
    tokens: torch.Tensor  # (B, K + 1, C) the keypoints' and the goal's memory tokens
    t3d: torch.Tensor  # (B, C) T_3D with the keypoints' and the goal's condition terms added
    reading: GoalReading
    context: torch.Tensor  # (B, 3C) what the reading was read by: concat(G, T_3D, Q)
    frames: torch.Tensor  # (B, F, 3, h, w) the frames the goal's nets read (:meth:`Goal.frames`)


class Goal(nn.Module):
    """``image_size``: the model's input size, the keypoint net's frame size unless ``config.image_size``."""

    def __init__(self, config: GoalConfig, dim: int, context_dim: int, image_size: int):
        super().__init__()
        self.config = config
        self.frame_size = config.image_size or image_size  # the side of every frame the goal's nets read
        self.keypoints = TableKeypoints(config, dim)
        self.pointer = KeypointGoal(config, dim, context_dim) if config.reader is None else None
        self.reader = GoalReader(config, dim, context_dim) if config.reader is not None else None

    @property
    def memory_tokens(self) -> int:
        return self.config.keypoints + 1

    def set_readout(self, readout: ReadoutConfig) -> None:
        """Read the reader another way from now on; ``config`` follows (and checks the readout)."""
        if self.reader is None:
            raise RoboFlow4DError("--readout sets how a goal reader is read: this model has none")
        self.config = dataclasses.replace(self.config, reader=dataclasses.replace(self.config.reader, readout=readout))
        self.reader.readout = readout

    def frames(self, images: torch.Tensor) -> torch.Tensor:
        """The frames of images (B, n, 3, H, W) the keypoint net reads, at ``frame_size``: (B, F, 3, h, w),
        the start frame, then for a reader the oldest history frame."""
        frames = images[:, [-1, 0]] if self.reader is not None else images[:, -1:]
        return resize_images(frames, self.frame_size)

    # ---- encoding ------------------------------------------------------------------------------------
    def encode(self, frames: torch.Tensor, camera: Camera, glob: torch.Tensor, t3d: torch.Tensor,
               pooled_points: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, draw: GoalDraw | None,
               fall_back: bool) -> GoalEncoding:
        """Keypoints of the start frame of ``frames`` (:meth:`frames`) and the goal read from them, with the
        condition's parts G, T_3D and Q and the flows' normalisation; ``draw``: training's
        (:meth:`draw`); ``fall_back``: the reader falls back on the start frame (planning only)."""
        keypoints = self.keypoints(frames[:, :1], *camera, mean, std)
        t3d = t3d + keypoints.condition
        context = torch.cat([glob, t3d, pooled_points], -1)
        given, glimpse_at, shift = (None, None, None) if draw is None else draw
        if self.pointer is not None:
            reading = self.pointer(context, keypoints.position, given)
        elif fall_back:
            features = torch.stack([keypoints.features, self.keypoints.trunk(frames[:, 1])], 1)
            reading = read_oldest_or_start(self.reader, features, frames[:, :2], *camera, context, mean, std, given,
                                           glimpse_at, shift)
        else:
            reading = self.reader(self.keypoints.trunk(frames[:, 1]), frames[:, 1], *camera, context, mean, std,
                                  given, glimpse_at, shift)
        tokens = torch.cat([keypoints.tokens, reading.embed[:, None]], 1)
        return GoalEncoding(tokens, t3d + reading.embed, reading, context, frames)

    # ---- training ------------------------------------------------------------------------------------
    def draw(self, target: torch.Tensor, camera: Camera, mean: torch.Tensor, std: torch.Tensor,
             generator: torch.Generator | None) -> GoalDraw:
        """For true goals ``target`` (B, 3, normalised): the goals the FlowDiT is given (``teacher_forcing``,
        moved by ``teacher_error``), and for a reader the goals' pixels and its glimpse's shifts."""
        b, device = target.shape[0], target.device
        given = None
        if self.config.teacher_forcing:
            forced = (torch.rand(b, generator=generator, device=device) < self.config.teacher_forcing)[:, None]
            given = torch.where(forced, target, torch.full_like(target, float("nan")))
            if self.config.teacher_error:
                given = GivenGoal(given, torch.rand(b, generator=generator, device=device) * self.config.teacher_error)
        if self.reader is None:
            return GoalDraw(given, None, None)
        return GoalDraw(given, self.pixel(target, camera, mean, std), self.shift(b, generator, device))

    def pixel(self, target: torch.Tensor, camera: Camera, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """(B, 2, image fractions) the pixel the reader is trained to find for goals ``target`` (B, 3,
        normalised): the goal minus its offset, projected."""
        return flow_space.project_to_image(target * std + mean - self.reader.offset, *camera)[0]

    def shift(self, b: int, generator: torch.Generator | None, device) -> torch.Tensor | None:
        """(B, 2, pixels) where the reader's glimpse is moved in training, uniformly within ``glimpse_jitter``."""
        jitter = self.config.reader.glimpse_jitter
        if not jitter:
            return None
        return (torch.rand(b, 2, generator=generator, device=device) * 2 - 1) * jitter

    def losses(self, encoding: GoalEncoding, target: torch.Tensor, draw: GoalDraw, mean: torch.Tensor,
               std: torch.Tensor, total: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The goal's losses of one batch by name, and ``total`` with each added, weighted, in turn: the
        read goal's squared error; for a reader its map's cross-entropy to the goal's pixel, its height's
        error, and the start head's on the start frame the keypoint net saw."""
        losses = {"goal": (encoding.reading.goal - target).square().sum(-1).mean()}
        total = total + self.config.lambda_goal * losses["goal"]
        if self.reader is None:
            return losses, total
        reader = self.config.reader
        losses["goal_pixel"] = pixel_loss(encoding.reading.log_weights, draw.pixel).mean()
        total = total + reader.lambda_pixel * losses["goal_pixel"]
        losses["goal_height"] = height_loss(encoding.reading.goal, target, std).mean()
        total = total + reader.lambda_height * losses["goal_height"]
        if self.reader.start_height is not None:
            start = encoding.frames[:, 0]  # the start frame, as the keypoint net saw it
            losses["goal_start_height"] = self.start_head_loss(start, target, draw.pixel, draw.shift, mean, std).mean()
            total = total + reader.lambda_height * losses["goal_start_height"]
        return losses, total

    def start_head_loss(self, frame: torch.Tensor, target: torch.Tensor, pixel: torch.Tensor,
                        shift: torch.Tensor | None, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """(B,) the squared height error (units of HEIGHT_SCALE) of the start head read from ``frame`` (B, 3,
        h, w) at ``pixel`` (B, 2, image fractions) moved by ``shift``, against the height of the goal
        ``target`` (B, 3, normalised) minus the offset."""
        reader = self.reader
        height = reader.glimpse_height(frame, pixel[:, None], shift, reader.start_height)[:, 0]
        z = (target * std + mean)[:, 2] - reader.offset[2]
        return (height - (z - reader.plane_z) / HEIGHT_SCALE).square()

    def view_losses(self, batch: dict, encoding: GoalEncoding, target: torch.Tensor, camera: Camera,
                    mean: torch.Tensor, std: torch.Tensor,
                    generator: torch.Generator | None) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The reader's losses on goal views (:mod:`roboflow4d.data.goal_views`): the frame it reads
        rendered again with the goal marker elsewhere (``view_image`` (B, 3, H, W), the marker at
        ``view_marker`` instead of ``marker``), read with each sample's own context. Where
        ``goal_follows_marker`` the sample's goal (``target``, normalised) moves with the marker. With carry
        views (``start_view_image``), the start head's too (:meth:`start_view_loss`). -> the losses by name
        and their weighted sum."""
        if self.reader is None:
            raise RoboFlow4DError("goal views train a goal reader: this model has none (goal.reader is null)")
        reader = self.config.reader
        image = batch["view_image"]
        b = image.shape[0]
        frame = resize_images(image[:, None], self.frame_size)[:, 0]
        moved = (batch["view_marker"] - batch["marker"]) * batch["goal_follows_marker"].to(image.dtype)[:, None]
        view_target = target + moved / std
        pixel = self.pixel(view_target, camera, mean, std)
        shift = self.shift(b, generator, image.device)
        reading = self.reader(self.keypoints.trunk(frame), frame, *camera, encoding.context, mean, std,
                              glimpse_at=pixel, glimpse_shift=shift)
        losses = {"view_pixel": pixel_loss(reading.log_weights, pixel).mean(),
                  "view_height": height_loss(reading.goal, view_target, std).mean()}
        if self.reader.start_height is not None:  # the start head reads these heights too
            losses["view_start_height"] = self.start_head_loss(frame, view_target, pixel, shift, mean, std).mean()
        if "start_view_image" in batch:
            losses["start_view_height"] = self.start_view_loss(batch, target, camera, mean, std, generator)
        weights = {"view_pixel": reader.lambda_pixel, "view_height": reader.lambda_height,
                   "view_start_height": reader.lambda_height, "start_view_height": reader.lambda_height}
        return losses, sum(weights[k] * v for k, v in losses.items())

    def start_view_loss(self, batch: dict, target: torch.Tensor, camera: Camera, mean: torch.Tensor,
                        std: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """The start head's squared height error on carry views (``train-flow --start-views``:
        ``start_view_image`` (B, 3, H, W), a frame of the episode's last atomic task with the marker at
        ``start_view_marker``), averaged over the samples whose goal follows the marker: another sample's
        goal, the cube say, is not where it was in that frame."""
        if self.reader is None or self.reader.start_height is None:
            raise RoboFlow4DError("carry views train the start frame's glimpse head: set goal.reader.start_head=true")
        frame = resize_images(batch["start_view_image"][:, None], self.frame_size)[:, 0]
        view_target = target + (batch["start_view_marker"] - batch["marker"]) / std
        pixel = self.pixel(view_target, camera, mean, std)
        shift = self.shift(len(frame), generator, frame.device)
        follows = batch["goal_follows_marker"].to(frame.dtype)
        errors = self.start_head_loss(frame, view_target, pixel, shift, mean, std)
        return (errors * follows).sum() / follows.sum().clamp(min=1.0)
