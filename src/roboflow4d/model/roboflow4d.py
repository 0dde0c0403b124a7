"""The RoboFlow4D world model: observation -> 3D gripper flow plan (B, N, K, 3), metres, world frame.

The FlowDiT denoises normalised flows in the world frame or in the start camera's image plane
(``flow_space``, see :mod:`roboflow4d.model.flow_space`); plans always come out in metres, world frame.

The observation (images, instruction, optional query points) is encoded ONCE per plan into a
:class:`Condition`; only the FlowDiT runs inside the denoising loop (the official release re-runs the
encoders at every step). Classifier-free guidance batches the conditional and unconditional passes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from roboflow4d.checkpoint import TRAINED_ON, load_weights_strict, read_model_meta, save_model_folder
from roboflow4d.config import override
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model import diffusion, flow_space
from roboflow4d.model.config import ModelConfig
from roboflow4d.model.encoders import (
    ObservationEncoder,
    PatchMemory,
    Perceiver3D,
    PointEncoder,
    point_crops,
    resize_images,
)
from roboflow4d.model.flow_dit import FlowDiT
from roboflow4d.model.goal.config import ReadoutConfig
from roboflow4d.model.goal.module import Goal, GoalDraw, GoalEncoding, snap_to_goal
from roboflow4d.model.layers import timestep_embedding
from roboflow4d.model.migrations import rename_v1_weights

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


@dataclass
class Condition:
    """An encoded observation: everything the FlowDiT needs, computed once per plan."""

    cond: torch.Tensor  # (B, 4C) concat(G, T_3D, Q, T_text)
    memory: torch.Tensor  # (B, M, C) context tokens for cross-attention
    point_embed: torch.Tensor  # (B, N, C) per-point query embeddings (zero without points)
    aligned: torch.Tensor  # (B, D) g(c_3D), for the alignment loss
    goal: GoalEncoding | None = None  # a model with a goal: the goal read (model/goal/), for its losses

    def select(self, keep: torch.Tensor, null: Condition) -> Condition:
        """Per sample, this condition where ``keep`` is True and ``null`` elsewhere (the losses' terms,
        ``aligned`` and the goal's, stay this condition's)."""
        def mix(a, b):
            return torch.where(keep.view(-1, *([1] * (a.dim() - 1))), a, b.expand_as(a))
        return Condition(mix(self.cond, null.cond), mix(self.memory, null.memory),
                         mix(self.point_embed, null.point_embed), self.aligned, self.goal)

    def repeat(self, times: int) -> Condition:
        """Each sample ``times`` times over (what the FlowDiT reads; not the goal's terms)."""
        return Condition(*(x.repeat_interleave(times, 0) for x in (self.cond, self.memory, self.point_embed,
                                                                    self.aligned)))

    def cat(self, other: Condition) -> Condition:
        """This condition's samples, then ``other``'s (broadcast to as many; not the goal's terms)."""
        return Condition(*(torch.cat([a, b.expand_as(a)]) for a, b in (
            (self.cond, other.cond), (self.memory, other.memory), (self.point_embed, other.point_embed),
            (self.aligned, other.aligned))))


class RoboFlow4D(nn.Module):
    def __init__(self, config: ModelConfig, *, hf_configs: dict | None = None, tokenizer=None):
        super().__init__()
        self._in_loss = False  # True while :meth:`loss` encodes: it reads as in training, in eval mode too
        self.config = config
        c = config.dim
        self.observation = ObservationEncoder(config, hf_configs, tokenizer)
        self.points = PointEncoder(config)
        self.perceiver = Perceiver3D(config)
        self.dit = FlowDiT(config)
        self.patch_memory = PatchMemory(config) if config.patch_memory else None
        self.goal = Goal(config.goal, c, 3 * c, config.image_size) if config.goal is not None else None
        num_memory = config.num_local if config.use_context_tokens else config.history
        if config.patch_memory:
            num_memory += (config.image_size // self.observation.dinov2.config.patch_size) ** 2
        if self.goal is not None:
            num_memory += self.goal.memory_tokens
        self.null_cond = nn.Parameter(torch.zeros(1, 4 * c))
        self.null_memory = nn.Parameter(torch.randn(1, num_memory, c) * 0.02)
        self.register_buffer("position_mean", torch.zeros(3))
        self.register_buffer("position_std", torch.ones(3))
        self.register_buffer("teacher_mean", torch.zeros(config.teacher_dim))
        self.register_buffer("teacher_std", torch.ones(config.teacher_dim))
        if config.uses_camera:  # the training camera, used when a plan is given none
            self.register_buffer("camera_intrinsic", torch.eye(3))  # normalised (image fractions)
            self.register_buffer("camera_extrinsic", torch.eye(3, 4))  # world -> camera
            self.register_buffer("reference_uv", torch.full((2,), 0.5))  # mean start pixel, for no points
        self._noise_scheduler = diffusion.training_scheduler(config.diffusion)
        self._alphas_cumprod = self._noise_scheduler.alphas_cumprod
        self._sampler = diffusion.sampling_scheduler(config.diffusion)  # built once, not per plan
        self._checked_steps: set[int] = set()  # step counts known to stay in the trained timestep range
        self._text_cache: dict[str, torch.Tensor] | None = None  # see cache_text

    # ---- normalisation -------------------------------------------------------------------------------
    def set_statistics(self, position_mean, position_std, teacher_mean=None, teacher_std=None) -> None:
        self.position_mean.copy_(torch.as_tensor(position_mean))
        self.position_std.copy_(torch.as_tensor(position_std))
        if teacher_mean is not None:
            self.teacher_mean.copy_(torch.as_tensor(teacher_mean))
            self.teacher_std.copy_(torch.as_tensor(teacher_std).clamp_min(1e-6))

    def set_camera(self, intrinsic, extrinsic, reference_uv) -> None:
        """The training camera (normalised intrinsics, world -> camera extrinsics) and the mean start pixel
        (image fractions) of a ``camera``-space model."""
        if not self.config.uses_camera:
            raise RoboFlow4DError("set_camera is for models that use a camera: flow_space 'camera' or a goal")
        self.camera_intrinsic.copy_(torch.as_tensor(intrinsic))
        self.camera_extrinsic.copy_(torch.as_tensor(extrinsic))
        self.reference_uv.copy_(torch.as_tensor(reference_uv))

    def flow_frame(self, query_uv: torch.Tensor, has_points: torch.Tensor, image_hw: tuple[int, int],
                   camera: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple | None:
        """What maps flows between the world and the network's space: None in world space; in camera
        space (reference pixels (B, N, 2) in image fractions, normalised intrinsics (B, 3, 3), extrinsics
        (B, 3, 4)). ``camera``: pixel intrinsics of ``image_hw`` images and extrinsics, per sample;
        None: the training camera."""
        if self.config.flow_space == "world":
            return None
        reference = torch.where(has_points[:, None, None], flow_space.image_fractions(query_uv, image_hw),
                                self.reference_uv)
        return reference, *self.start_camera(query_uv.shape[0], image_hw, camera, query_uv)

    def start_camera(self, b: int, image_hw: tuple[int, int], camera: tuple | None,
                     like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The start frame's camera per sample, as the network uses it: normalised intrinsics (B, 3, 3)
        and extrinsics (B, 3, 4). ``camera``: pixel intrinsics of ``image_hw`` images and extrinsics;
        None: the training camera. ``like``: a tensor of the dtype and device to use."""
        if camera is None:
            return self.camera_intrinsic.expand(b, 3, 3), self.camera_extrinsic.expand(b, 3, 4)
        intrinsic, extrinsic = (torch.as_tensor(c, dtype=like.dtype, device=like.device) for c in camera)
        if intrinsic.shape != (b, 3, 3) or extrinsic.shape != (b, 3, 4):
            raise RoboFlow4DError(f"camera must be intrinsics ({b}, 3, 3) and extrinsics ({b}, 3, 4), got "
                                  f"{tuple(intrinsic.shape)} and {tuple(extrinsic.shape)}")
        return flow_space.normalised_intrinsic(intrinsic, image_hw), extrinsic

    def normalise(self, flow: torch.Tensor, frame: tuple | None = None) -> torch.Tensor:
        """World flows (B, N, K, 3) -> the network's normalised space (``frame`` from :meth:`flow_frame`)."""
        if frame is not None:
            flow = flow_space.world_to_camera_space(flow, *frame)
        return (flow - self.position_mean) / self.position_std

    def denormalise(self, x: torch.Tensor, frame: tuple | None = None) -> torch.Tensor:
        x = x * self.position_std + self.position_mean
        return x if frame is None else flow_space.camera_space_to_world(x, *frame)

    def _query_points(self, query_uv: torch.Tensor | None, has_points: torch.Tensor | None, b: int,
                      device) -> tuple[torch.Tensor, torch.Tensor]:
        """The query points and which samples have them, as the model uses them (none when it is built
        without query points)."""
        if query_uv is None or not self.config.use_query_points:
            return (torch.zeros(b, self.config.num_points, 2, device=device),
                    torch.zeros(b, dtype=torch.bool, device=device))
        if has_points is None:
            has_points = torch.ones(b, dtype=torch.bool, device=device)
        return query_uv, has_points

    # ---- the network ---------------------------------------------------------------------------------
    def encode(self, images: torch.Tensor, instructions: list[str], query_uv: torch.Tensor | None = None,
               has_points: torch.Tensor | None = None, camera: tuple | None = None,
               goal: torch.Tensor | None = None, draw: GoalDraw | None = None) -> Condition:
        """Encode an observation: images (B, n, 3, H, W) in [0, 1], B instructions, query points (B, N, 2);
        ``camera`` and ``goal`` as in :meth:`plan`; ``draw``: training's goal inputs (:meth:`Goal.draw`)."""
        b = images.shape[0]
        query_uv, has_points = self._query_points(query_uv, has_points, b, images.device)
        image_hw = tuple(images.shape[-2:])  # the query points' pixel frame
        crops = point_crops(images[:, -1], query_uv, self.config.point_crop) if self.config.point_crop else None
        start_camera = goal_frames = None
        if self.goal is not None:
            start_camera = self.start_camera(b, image_hw, camera, images)
            goal_frames = self.goal.frames(images)
        if goal is not None:
            if self.goal is None:
                raise RoboFlow4DError("a goal can only be given to a model that reads one (its config has no goal)")
            draw = GoalDraw(self.normalise(goal), None, None)
        images = resize_images(images, self.config.image_size)
        glob, t3d, pooled_points, memory, point_embed, aligned, goal_encoding = self.encode_visual(
            images, query_uv, has_points, image_hw, crops, start_camera, goal_frames, draw)
        text = self.encode_text(instructions, images.device)
        return Condition(torch.cat([glob, t3d, pooled_points, text], dim=-1), memory, point_embed, aligned,
                         goal_encoding)

    @property
    def falls_back(self) -> bool:
        """Whether the goal reader reads the start frame too, to fall back on where the oldest frame's map
        is flat (``readout.fallback_peak``; planning only: not in training, nor in the losses that
        validation computes in eval mode)."""
        return (self.goal is not None and self.goal.reader is not None
                and bool(self.goal.reader.readout.fallback_peak) and not self.training and not self._in_loss)

    def set_readout(self, readout: ReadoutConfig) -> None:
        """Read this model's goal reader another way from now on (``--readout``; no weights change)."""
        if self.goal is None:
            raise RoboFlow4DError("--readout sets how a goal reader is read: this model has no goal")
        self.goal.set_readout(readout)
        self.config = self.config.replace(goal=self.goal.config)

    def encode_visual(self, images: torch.Tensor, query_uv: torch.Tensor, has_points: torch.Tensor,
                      image_hw: tuple[int, int], crops: torch.Tensor | None = None,
                      start_camera: tuple[torch.Tensor, torch.Tensor] | None = None,
                      goal_frames: torch.Tensor | None = None,
                      draw: GoalDraw | None = None) -> tuple:
        """The tensor-only part of :meth:`encode` (images at the model's size, points in pixels of
        ``image_hw``; no text), so it can be compiled whole: -> G, T_3D, Q, the FlowDiT's memory (context
        tokens, with ``patch_memory`` the start frame's patch tokens, with a goal its tokens), point
        embeddings, g(c_3D) and the goal's encoding (None without a goal). ``crops``: the start frame's
        pixels around the query points for ``point_crop``; ``start_camera`` (normalised intrinsics and
        extrinsics, :meth:`start_camera`), ``goal_frames`` (:meth:`Goal.frames`) and ``draw``: the goal's."""
        glob, context, start_grid = self.observation.encode_images(images)
        pooled_points, point_embed = self.points(query_uv, image_hw, has_points, start_grid, crops)
        t3d, aligned = self.perceiver(context)
        memory, goal = [context], None
        if self.patch_memory is not None:
            memory.append(self.patch_memory(start_grid))
        if self.goal is not None:
            goal = self.goal.encode(goal_frames, start_camera, glob, t3d, pooled_points, self.position_mean,
                                    self.position_std, draw, self.falls_back)
            memory.append(goal.tokens)
            t3d = goal.t3d
        return glob, t3d, pooled_points, torch.cat(memory, 1), point_embed, aligned, goal

    @torch.inference_mode()
    def locate_keypoints(self, images: torch.Tensor, camera: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A goal model's keypoints of the start frames of images (B, n, 3, H, W): world points (B, K, 3,
        metres) and pixels (B, K, 2, in pixels of the input images)."""
        if self.goal is None:
            raise RoboFlow4DError("this model has no keypoints (its config has no goal)")
        b, image_hw = images.shape[0], tuple(images.shape[-2:])
        start_camera = self.start_camera(b, image_hw, camera, images)
        frames = self.goal.frames(images)[:, :1]
        keypoints = self.goal.keypoints(frames, *start_camera, self.position_mean, self.position_std)
        return keypoints.points, keypoints.uv * keypoints.uv.new_tensor([image_hw[1], image_hw[0]])

    @torch.inference_mode()
    def read_goal(self, images: torch.Tensor, instructions: list[str], query_uv: torch.Tensor | None = None,
                  camera: tuple | None = None) -> torch.Tensor:
        """A goal model's goal for observations as in :meth:`plan`: (B, 3), metres, world frame; the point
        its FlowDiT is told the gripper's points end around."""
        if self.goal is None:
            raise RoboFlow4DError("this model reads no goal (its config has no goal)")
        return self.denormalise(self.encode(images, instructions, query_uv, camera=camera).goal.reading.goal)

    def encode_text(self, instructions: list[str], device) -> torch.Tensor:
        """T_text (B, C); with :meth:`cache_text` on, each instruction's features are computed once."""
        if self._text_cache is None or torch.is_grad_enabled() or self.training:
            return self.observation.encode_text(instructions, device)
        missing = sorted({t for t in instructions if t not in self._text_cache})
        if missing:
            for text, feature in zip(missing, self.observation.encode_text(missing, device), strict=True):
                self._text_cache[text] = feature.clone()
        return torch.stack([self._text_cache[t] for t in instructions]).to(device)

    def cache_text(self, enabled: bool = True) -> None:
        """Keep each instruction's text features while planning (an episode repeats one instruction). Only
        used outside training and autograd; turn it off (which empties it) before changing the weights."""
        self._text_cache = {} if enabled else None

    def null_condition(self, like: Condition) -> Condition:
        b = like.cond.shape[0]
        return Condition(self.null_cond.expand(b, -1), self.null_memory.expand(b, -1, -1),
                         torch.zeros_like(like.point_embed), like.aligned)

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, condition: Condition) -> torch.Tensor:
        t_embed = timestep_embedding(t, self.config.dim)
        return self.dit(x_t, t_embed, condition.cond, condition.memory, condition.point_embed)

    # ---- training ------------------------------------------------------------------------------------
    def loss(self, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """L = L_diff + λ_align L_align + λ_smooth L_smooth on a batch from FlowDataset (+ the goal's losses,
        :meth:`Goal.losses`, for a model with a goal)."""
        cfg = self.config.diffusion
        images, flow = batch["images"], batch["flow"]
        b, device = flow.shape[0], flow.device

        def bernoulli(p):
            return torch.rand(b, generator=generator, device=device) < p

        query_uv, has_points = self._query_points(batch["query_uv"], ~bernoulli(self.config.point_drop_prob), b,
                                                  device)
        x0 = self.normalise(flow, self.flow_frame(query_uv, has_points, tuple(images.shape[-2:])))
        goal_target = x0[:, :, -1].mean(1)  # the centroid of all N points, whichever the losses see
        visibility = batch["visibility"]
        keep = training_points(b, x0.shape[1], self.config.train_points, generator, device)
        if keep is not None:
            query_uv, x0, visibility = (take_points(x, keep) for x in (query_uv, x0, visibility))
        draw = None
        if self.goal is not None:  # what the goal is trained with: given goals, where the reader looks
            camera = self.start_camera(b, tuple(images.shape[-2:]), None, flow)
            draw = self.goal.draw(goal_target, camera, self.position_mean, self.position_std, generator)
        self._in_loss = True
        try:
            condition = self.encode(images, batch["instruction"], query_uv, has_points, draw=draw)
        finally:
            self._in_loss = False
        condition = condition.select(~bernoulli(cfg.p_uncond), self.null_condition(condition))
        noise = torch.randn(x0.shape, generator=generator, device=device)
        t = torch.randint(int(cfg.train_t_min * cfg.train_timesteps), cfg.train_timesteps, (b,), generator=generator,
                          device=device)
        x_t = self._noise_scheduler.add_noise(x0, noise, t)
        v_target = self._noise_scheduler.get_velocity(x0, noise, t)
        v_pred = self.velocity(x_t, t, condition)
        weight = visibility + cfg.hidden_weight * (1 - visibility)
        losses = {"diff": diffusion.weighted_v_loss(v_pred, v_target, weight)}
        x0_pred = diffusion.predicted_x0(x_t, v_pred, self._alphas_cumprod, t)
        losses["smooth"] = diffusion.smoothness_loss(x0_pred, cfg.charbonnier_eps)
        total = losses["diff"] + cfg.lambda_smooth * losses["smooth"]
        if self.config.use_alignment:
            teacher = (batch["teacher"] - self.teacher_mean) / self.teacher_std
            losses["align"] = diffusion.alignment_loss(condition.aligned, teacher)
            total = total + cfg.lambda_align * losses["align"]
        if self.goal is not None:
            goal_terms, total = self.goal.losses(condition.goal, goal_target, draw, self.position_mean,
                                                 self.position_std, total)
            losses.update(goal_terms)
            if "view_image" in batch:  # goal views (train-flow --goal-views): the reader reads them too
                views, views_total = self.goal.view_losses(batch, condition.goal, goal_target, camera,
                                                           self.position_mean, self.position_std, generator)
                losses.update(views)
                total = total + views_total
        losses["total"] = total
        return losses

    # ---- planning ------------------------------------------------------------------------------------
    @torch.inference_mode()
    def plan(self, images: torch.Tensor, instructions: list[str], query_uv: torch.Tensor | None = None, *,
             num_samples: int = 1, steps: int | None = None, cfg_scale: float | None = None,
             generator: torch.Generator | None = None,
             camera: tuple[torch.Tensor, torch.Tensor] | None = None,
             goal: torch.Tensor | None = None, snap: bool = False) -> torch.Tensor:
        """Flow plans (B, S, N, K, 3) in metres, world frame; the observation is encoded once, then only
        the DiT runs. ``camera`` (a model that uses one: camera-space flows or a goal's keypoints): the start
        frame's pixel intrinsics (B, 3, 3) and world -> camera extrinsics (B, 3, 4); None: the camera the
        model was trained with. ``goal`` (B, 3), metres, world frame (a model with a goal): where
        the gripper's points are to end around (the mean of the points at the last keyframe), given to the
        FlowDiT in place of the goal the model reads from its keypoints; None: the goal it reads. ``snap`` (a
        model with a goal): each plan bent to end exactly at that goal (:func:`snap_to_goal`; the FlowDiT alone
        ends its plans near it, centimetres off)."""
        if snap and self.goal is None:
            raise RoboFlow4DError("snapping bends plans onto the goal a model reads: this model reads none")
        cfg = self.config.diffusion
        w = cfg.cfg_scale if cfg_scale is None else cfg_scale
        b = images.shape[0]
        query_uv, has_points = self._query_points(query_uv, None, b, images.device)
        frame = self.flow_frame(query_uv, has_points, tuple(images.shape[-2:]), camera)
        encoded = self.encode(images, instructions, query_uv, has_points, camera, goal)
        condition = encoded.repeat(num_samples)
        if w != 0:
            condition = condition.cat(self.null_condition(condition))
        shape = (b * num_samples, self.config.num_points, self.config.num_keyframes, 3)

        def denoise(x_t, t):
            if w == 0:
                return self.velocity(x_t, t, condition)
            v = self.velocity(torch.cat([x_t, x_t]), torch.cat([t, t]), condition)  # one batched pass
            return diffusion.guided(*v.chunk(2), w)

        steps = steps or cfg.sample_steps
        self._check_trained_timesteps(steps)
        x0 = diffusion.sample(denoise, shape, self._sampler, steps, generator=generator, device=images.device)
        if frame is not None:
            frame = tuple(f.repeat_interleave(num_samples, 0) for f in frame)
        plans = self.denormalise(x0, frame).view(b, num_samples, *shape[1:])
        if snap:
            plans = snap_to_goal(plans, goal if goal is not None else self.denormalise(encoded.goal.reading.goal))
        return plans

    def _check_trained_timesteps(self, steps: int) -> None:
        """Refuse a step count whose timesteps reach below the range the model was trained on (checked
        once per step count, not per plan)."""
        cfg = self.config.diffusion
        lowest_trained = int(cfg.train_t_min * cfg.train_timesteps)
        if lowest_trained == 0 or steps in self._checked_steps:
            return

        def lowest(count: int) -> int:
            self._sampler.set_timesteps(count)
            return int(self._sampler.timesteps.min())

        if lowest(steps) >= lowest_trained:
            self._checked_steps.add(steps)
        else:
            allowed = [s for s in range(1, 11) if lowest(s) >= lowest_trained]
            raise RoboFlow4DError(f"this model was trained on timesteps >= {lowest_trained} only "
                                  f"(train_t_min {cfg.train_t_min}); {steps} sampling steps would reach below: "
                                  f"use --steps {' or '.join(map(str, allowed)) or 1}")

    # ---- files ---------------------------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path) -> None:
        folder = Path(folder)
        meta = {"model": dataclasses.asdict(self.config),
                "transformers": {"dinov2": self.observation.dinov2.config.to_dict(),
                                 "siglip": self.observation.siglip.config.to_dict()}}
        if self.config.text_weights:
            self.observation.encode_text(["x"], "cpu")  # make sure the tokenizer is loaded
            self.observation.tokenizer.save_pretrained(folder / "tokenizer")
        save_model_folder(folder, self, meta, weights_name=WEIGHTS_NAME, config_name=CONFIG_NAME)

    @classmethod
    def from_pretrained(cls, folder: str | Path, device: str | torch.device = "cpu",
                        readout: list[str] | None = None) -> RoboFlow4D:
        """Rebuild a saved model exactly; a folder whose config and tensors disagree is refused.
        ``readout``: ``key=value`` changes to how its goal reader is read (``--readout``; no weight changes)."""
        folder = Path(folder)
        meta = read_model_meta(folder, weights_name=WEIGHTS_NAME, config_name=CONFIG_NAME, what="RoboFlow4D model")
        try:
            config = ModelConfig.from_dict(meta["model"])
        except (KeyError, TypeError, RoboFlow4DError) as err:
            raise RoboFlow4DError(f"{folder / CONFIG_NAME} is not a RoboFlow4D config this version reads: "
                                  f"{err}") from err
        if "transformers" not in meta:
            raise RoboFlow4DError(f"{folder / CONFIG_NAME} lacks its encoders' configs ('transformers'): save the "
                                  "model again with save_pretrained")
        tokenizer = None
        if config.text_weights:
            from transformers import AutoTokenizer

            if not (folder / "tokenizer").is_dir():
                raise RoboFlow4DError(f"{folder} names text weights but has no tokenizer/ folder: save the model "
                                      "again with save_pretrained")
            tokenizer = AutoTokenizer.from_pretrained(folder / "tokenizer", local_files_only=True)
        model = cls(config, hf_configs=meta["transformers"], tokenizer=tokenizer)  # nothing from the hub
        rename = rename_v1_weights if meta["model"].get("config_version", 1) == 1 else None
        load_weights_strict(model, folder / WEIGHTS_NAME, CONFIG_NAME, rename)
        model.trained_on = meta.get(TRAINED_ON)
        if readout:
            if config.goal is None or config.goal.reader is None:
                raise RoboFlow4DError(f"--readout sets how a goal reader is read: {folder} has none")
            model.set_readout(override(config.goal.reader.readout, readout))
        return model.to(device).eval()


def training_points(b: int, n: int, keep: int, generator: torch.Generator | None,
                    device) -> torch.Tensor | None:
    """Which ``keep`` of the N points each of b samples trains on (``train_points``): indices (B, keep), a
    random subset per sample in ascending order; None when every point is kept (keep 0 or >= n)."""
    if keep <= 0 or keep >= n:
        return None
    order = torch.rand(b, n, generator=generator, device=device).argsort(1)
    return order[:, :keep].sort(1).values


def take_points(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, N, ...) at the points ``index`` (B, M): (B, M, ...)."""
    return x[torch.arange(x.shape[0], device=x.device)[:, None], index]
