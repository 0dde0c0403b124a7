"""A diffusion policy over action chunks, optionally conditioned on a RoboFlow4D flow plan.

f_cond = [f_base ; f_flow]: f_base holds the image features (of the wrist camera too with ``wrist_camera``)
and the proprioceptive state of the last ``obs_horizon`` steps (and the instruction when ``use_language``),
f_flow the pooled flow plan. Actions and states are scaled to [-1, 1] with the training set's per-dimension
range (Diffusion Policy's convention), plans are standardised with the flow statistics. A chunk starts at
the current step: ``act`` returns the first ``action_horizon`` of the ``pred_horizon`` predicted actions.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import nn

from roboflow4d.checkpoint import TRAINED_ON, load_weights_strict, read_model_meta, save_model_folder
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model import diffusion
from roboflow4d.policy.config import PolicyConfig
from roboflow4d.policy.denoisers import build_denoiser
from roboflow4d.policy.encoders import FlowEncoder, ImageEncoder, TextEncoder

CONFIG_NAME = "policy_config.json"
WEIGHTS_NAME = "policy.safetensors"


def _schedulers(config: PolicyConfig):
    from diffusers import DDIMScheduler, DDPMScheduler

    cfg = config.diffusion
    kwargs = dict(num_train_timesteps=cfg.train_timesteps, beta_schedule=cfg.beta_schedule,
                  prediction_type=cfg.prediction_type, clip_sample=True)
    return DDPMScheduler(**kwargs), DDIMScheduler(**kwargs, set_alpha_to_one=True,
                                                  timestep_spacing=cfg.timestep_spacing)


class RangeNormaliser(nn.Module):
    """Per-dimension affine map of [low, high] onto [-1, 1]; constant dimensions map to 0."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("low", -torch.ones(dim))
        self.register_buffer("high", torch.ones(dim))

    def fit(self, low: torch.Tensor, high: torch.Tensor) -> None:
        self.low.copy_(torch.as_tensor(low, dtype=torch.float32))
        self.high.copy_(torch.as_tensor(high, dtype=torch.float32))

    def _half_range(self) -> torch.Tensor:
        return ((self.high - self.low) / 2).clamp_min(1e-4)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - (self.high + self.low) / 2) / self._half_range()

    def denormalise(self, y: torch.Tensor) -> torch.Tensor:
        return y * self._half_range() + (self.high + self.low) / 2


def random_goal_offsets(plans: torch.Tensor, max_length: float, generator: torch.Generator | None = None
                        ) -> torch.Tensor:
    """For plans (B, N, K, 3): per plan a 3D offset of length uniform in [0, ``max_length``], its direction
    uniform on the sphere, applied to keyframe k by k / (K - 1) of it (the first keyframe, where the gripper
    is, stays); returns the offsets, (B, 1, K, 3), to add."""
    b, k = plans.shape[0], plans.shape[-2]
    direction = torch.randn(b, 3, generator=generator, device=plans.device)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    length = max_length * torch.rand(b, 1, generator=generator, device=plans.device)
    weights = torch.arange(k, device=plans.device, dtype=plans.dtype) / max(k - 1, 1)
    return (length * direction)[:, None, None, :] * weights[None, None, :, None]


class FlowPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, *, resnet_config: dict | None = None):
        super().__init__()
        self.config = config
        self.image = ImageEncoder(config, resnet_config)
        self.wrist = ImageEncoder(config, resnet_config) if config.wrist_camera else None
        self.text = TextEncoder(config.vision_dim, config.text_max_length) if config.use_language else None
        self.flow = FlowEncoder(config) if config.use_flow else None
        self.actions = RangeNormaliser(config.action_dim)
        self.states = RangeNormaliser(config.state_dim)
        self.register_buffer("flow_mean", torch.zeros(3))
        self.register_buffer("flow_std", torch.ones(3))
        self.denoiser = build_denoiser(config, self.cond_dim)
        self._train_scheduler, self._sampler = _schedulers(config)

    @property
    def cond_dim(self) -> int:
        c = self.config
        views = 2 if c.wrist_camera else 1
        return (c.obs_horizon * (views * c.vision_dim + c.state_dim) + (c.vision_dim if c.use_language else 0)
                + (c.flow_dim if c.use_flow else 0))

    def set_statistics(self, action_range, state_range, flow_mean=None, flow_std=None) -> None:
        self.actions.fit(*action_range)
        self.states.fit(*state_range)
        if flow_mean is not None:
            self.flow_mean.copy_(torch.as_tensor(flow_mean))
            self.flow_std.copy_(torch.as_tensor(flow_std).clamp_min(1e-6))

    # ---- conditioning --------------------------------------------------------------------------------
    def condition(self, images: torch.Tensor, state: torch.Tensor, instructions: list[str] | None = None,
                  plan: torch.Tensor | None = None, has_plan: torch.Tensor | None = None,
                  wrist_images: torch.Tensor | None = None) -> torch.Tensor:
        """images (B, To, 3, H, W) in [0, 1], state (B, To, S), plan (B, N, K, 3) metres, wrist_images like
        images (a ``wrist_camera`` policy) -> f_cond (B, D)."""
        b, to = images.shape[:2]
        if to != self.config.obs_horizon or state.shape[1] != to:
            raise RoboFlow4DError(f"the policy observes {self.config.obs_horizon} steps, got images of {to} "
                                  f"and states of {state.shape[1]}")
        parts = [self.image(images.flatten(0, 1)).view(b, -1)]
        if self.wrist is not None:
            if wrist_images is None or wrist_images.shape != images.shape:
                raise RoboFlow4DError("this policy reads the wrist camera too: pass wrist_images shaped like images"
                                      f" {tuple(images.shape)}")
            parts.append(self.wrist(wrist_images.flatten(0, 1)).view(b, -1))
        parts.append(self.states.normalise(state).flatten(1))
        if self.text is not None:
            parts.append(self.text(instructions or [""] * b))
        if self.flow is not None:
            if plan is None:
                plan = torch.zeros(b, self.config.num_points, self.config.num_keyframes, 3, device=images.device)
                has_plan = torch.zeros(b, dtype=torch.bool, device=images.device)
            elif has_plan is None:
                has_plan = torch.ones(b, dtype=torch.bool, device=images.device)
            parts.append(self.flow((plan - self.flow_mean) / self.flow_std, has_plan))
        return torch.cat(parts, dim=-1)

    # ---- training ------------------------------------------------------------------------------------
    def loss(self, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Denoising loss on a batch from :class:`~roboflow4d.policy.data.PolicyDataset`."""
        actions = self.actions.normalise(batch["actions"])
        b, device = actions.shape[0], actions.device
        plan, has_plan = batch.get("plan"), batch.get("has_plan")
        if self.flow is not None and plan is not None:
            if self.config.plan_goal_offset > 0:
                plan = plan + random_goal_offsets(plan, self.config.plan_goal_offset, generator)
            if self.config.flow_noise_std > 0:
                plan = plan + self.config.flow_noise_std * torch.randn(plan.shape, generator=generator,
                                                                       device=device)
            keep = torch.rand(b, generator=generator, device=device) >= self.config.plan_drop_prob
            has_plan = keep if has_plan is None else has_plan & keep
        cond = self.condition(batch["images"], batch["state"], batch.get("instruction"), plan, has_plan,
                              batch.get("wrist_images"))
        noise = torch.randn(actions.shape, generator=generator, device=device)
        t = torch.randint(0, self.config.diffusion.train_timesteps, (b,), generator=generator, device=device)
        noisy = self._train_scheduler.add_noise(actions, noise, t)
        pred = self.denoiser(noisy, t, cond)
        kind = self.config.diffusion.prediction_type
        target = {"epsilon": noise, "sample": actions,
                  "v_prediction": self._train_scheduler.get_velocity(actions, noise, t)}[kind]
        mse = ((pred - target) ** 2).mean()
        return {"mse": mse, "total": mse}

    # ---- acting --------------------------------------------------------------------------------------
    @torch.inference_mode()
    def predict(self, images: torch.Tensor, state: torch.Tensor, instructions: list[str] | None = None,
                plan: torch.Tensor | None = None, *, allow_no_plan: bool = False, steps: int | None = None,
                generator: torch.Generator | None = None, wrist_images: torch.Tensor | None = None) -> torch.Tensor:
        """The whole predicted chunk (B, pred_horizon, A) in action units."""
        if self.flow is not None and plan is None and not allow_no_plan:
            raise RoboFlow4DError("this policy was trained with flow plans: pass a plan, or allow_no_plan=True "
                                  "to fall back to its no-plan token")
        if self.flow is None and plan is not None:
            raise RoboFlow4DError("this policy was trained without flow plans (--flow none): pass no plan")
        cond = self.condition(images, state, instructions, plan, wrist_images=wrist_images)
        return self.predict_from_condition(cond, steps=steps, generator=generator)

    @torch.inference_mode()
    def predict_from_condition(self, cond: torch.Tensor, *, steps: int | None = None,
                               generator: torch.Generator | None = None) -> torch.Tensor:
        shape = (cond.shape[0], self.config.pred_horizon, self.config.action_dim)
        x = diffusion.sample(lambda x_t, t: self.denoiser(x_t, t, cond), shape, self._sampler,
                             steps or self.config.diffusion.sample_steps, generator=generator,
                             device=cond.device)
        return self.actions.denormalise(x.clamp(-1, 1))

    def set_sampling(self, steps: int | None = None, spacing: str | None = None) -> None:
        """Change how chunks are sampled (inference only: the weights do not depend on it)."""
        diff = self.config.diffusion
        diff = dataclasses.replace(diff, sample_steps=steps or diff.sample_steps,
                                   timestep_spacing=spacing or diff.timestep_spacing)
        self.config = self.config.replace(diffusion=diff)
        self._sampler = _schedulers(self.config)[1]

    def act(self, obs: dict, plan: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """obs: ``images`` (B, To, 3, H, W) in [0, 1], ``state`` (B, To, S), optional ``instruction`` and
        ``wrist_images``; returns the chunk to execute, (B, action_horizon, A)."""
        chunk = self.predict(obs["images"], obs["state"], obs.get("instruction"), plan,
                             wrist_images=obs.get("wrist_images"), **kwargs)
        return chunk[:, : self.config.action_horizon]

    # ---- files ---------------------------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path) -> None:
        meta = {"policy": dataclasses.asdict(self.config)}
        if self.image.resnet:
            meta["resnet"] = self.image.backbone.config.to_dict()
        save_model_folder(folder, self, meta, weights_name=WEIGHTS_NAME, config_name=CONFIG_NAME)

    @classmethod
    def from_pretrained(cls, folder: str | Path, device: str | torch.device = "cpu") -> FlowPolicy:
        folder = Path(folder)
        meta = read_model_meta(folder, weights_name=WEIGHTS_NAME, config_name=CONFIG_NAME, what="policy")
        try:
            config = PolicyConfig.from_dict(meta["policy"])
        except (KeyError, TypeError) as err:
            raise RoboFlow4DError(f"{folder / CONFIG_NAME} is not a policy config: {err}") from err
        if config.vision != "cnn" and "resnet" not in meta:
            raise RoboFlow4DError(f"{folder / CONFIG_NAME} lacks its ResNet's config ('resnet'): save the policy "
                                  "again with save_pretrained")
        model = cls(config, resnet_config=meta.get("resnet"))  # the weights file holds the vision tower too
        load_weights_strict(model, folder / WEIGHTS_NAME, CONFIG_NAME)
        model.trained_on = meta.get(TRAINED_ON)
        return model.to(device).eval()
