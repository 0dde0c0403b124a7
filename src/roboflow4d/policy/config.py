"""Policy configuration and its presets.

Horizons default to ManiSkill's Diffusion Policy baseline (observe 2 steps, predict 16 actions, execute 8):
ManiSkill episodes are short (PushCube demonstrations take ~40-80 control steps), so a 20-step chunk as in
the paper's LIBERO setting would cover half an episode open-loop. LIBERO runs use ``pred_horizon=20``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from roboflow4d.config import config_from_dict
from roboflow4d.errors import RoboFlow4DError

DENOISERS = ("dp", "dit")


@dataclass(frozen=True)
class ActionDiffusionConfig:
    train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"  # Diffusion Policy's choice
    prediction_type: str = "epsilon"
    sample_steps: int = 10  # DDIM steps at inference
    # where those steps sit: "leading" (diffusers' default: 10 steps start at t=90, 1 step at t=0) or
    # "trailing" (they end at t=T-1, so even one step starts from pure noise); see docs/results/speed.md
    timestep_spacing: str = "leading"

    def __post_init__(self) -> None:
        if not 1 <= self.sample_steps <= self.train_timesteps:
            raise RoboFlow4DError(f"sample_steps must be in [1, {self.train_timesteps}], got {self.sample_steps}")
        if self.timestep_spacing not in ("leading", "trailing"):
            raise RoboFlow4DError(f"timestep_spacing must be leading or trailing, got {self.timestep_spacing!r}")
        if self.prediction_type not in ("epsilon", "sample", "v_prediction"):
            raise RoboFlow4DError(f"prediction_type must be epsilon, sample or v_prediction, "
                                  f"got {self.prediction_type!r}")


@dataclass(frozen=True)
class PolicyConfig:
    denoiser: str = "dp"  # "dp": 1D temporal UNet with FiLM (Chi et al.); "dit": transformer with adaLN
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8  # executed steps per chunk
    action_dim: int = 8
    state_dim: int = 16  # qpos (9) + TCP pose (7)
    image_size: int = 64
    vision: str = "cnn"  # "cnn" (small GroupNorm CNN) or "resnet18" (transformers ResNet, GroupNorm)
    vision_weights: str | None = None  # a transformers ResNet hub id or local folder (resnet18 only)
    vision_dim: int = 128
    # LIBERO's eye-in-hand camera beside the third-person view, through an image encoder of its own (episodes
    # collected with --wrist; the authors' LIBERO policies see both)
    wrist_camera: bool = False
    use_language: bool = False
    text_max_length: int = 32
    # the flow plan
    use_flow: bool = False
    num_points: int = 32
    num_keyframes: int = 10
    flow_dim: int = 64
    flow_noise_std: float = 0.0  # metres of Gaussian noise on training plans (augmentation)
    # metres: each training plan's goal moved by a random offset of length uniform in [0, this], keyframe k of K
    # by k / (K - 1) of it, as the plan-error ladder moves the loop's plans (a policy that learns to use plans
    # that are off by a planner's error)
    plan_goal_offset: float = 0.0
    plan_drop_prob: float = 0.1  # training: hide the plan so the no-plan fallback token is learned too
    # denoisers
    unet_dims: tuple[int, ...] = (32, 64, 128)  # the paper preset: Diffusion Policy's (256, 512, 1024)
    unet_kernel: int = 5
    unet_groups: int = 8
    dit_dim: int = 128
    dit_depth: int = 4
    dit_heads: int = 4
    diffusion: ActionDiffusionConfig = field(default_factory=ActionDiffusionConfig)

    def __post_init__(self) -> None:
        if self.denoiser not in DENOISERS:
            raise RoboFlow4DError(f"--policy must be one of {', '.join(DENOISERS)}, got {self.denoiser!r}")
        if not 1 <= self.action_horizon <= self.pred_horizon:
            raise RoboFlow4DError(f"action_horizon must be in [1, pred_horizon={self.pred_horizon}], "
                                  f"got {self.action_horizon}")
        if self.vision not in ("cnn", "resnet18"):
            raise RoboFlow4DError(f"vision must be 'cnn' or 'resnet18', got {self.vision!r}")
        if self.pred_horizon % 2 ** (len(self.unet_dims) - 1):
            raise RoboFlow4DError(f"pred_horizon {self.pred_horizon} must be divisible by "
                                  f"{2 ** (len(self.unet_dims) - 1)} (the UNet downsamples it)")
        if not self.plan_goal_offset >= 0 or not self.flow_noise_std >= 0:
            raise RoboFlow4DError(f"plan_goal_offset and flow_noise_std are metres >= 0, got {self.plan_goal_offset} "
                                  f"and {self.flow_noise_std}")
        if self.dit_dim % self.dit_heads:
            raise RoboFlow4DError(f"dit_dim {self.dit_dim} must be divisible by dit_heads {self.dit_heads}")

    def replace(self, **changes) -> PolicyConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict) -> PolicyConfig:
        return config_from_dict(cls, data)


PRESETS = {
    # predicting the clean chunk ("sample") instead of the noise: at this training budget its held-out error is
    # 1/12 of epsilon prediction's, and it stays there down to one sampling step (docs/results/speed.md)
    "cpu-tiny": PolicyConfig(diffusion=ActionDiffusionConfig(prediction_type="sample", sample_steps=2,
                                                             timestep_spacing="trailing")),
    # the sizes of the published baselines: ResNet-18 views, DP's UNet widths, a DiT of width 256
    "paper": PolicyConfig(image_size=128, vision="resnet18", vision_dim=512, unet_dims=(256, 512, 1024),
                          flow_dim=256, dit_dim=256, dit_depth=8, dit_heads=8, pred_horizon=16),
}


def policy_preset(name: str) -> PolicyConfig:
    if name not in PRESETS:
        raise RoboFlow4DError(f"unknown policy preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
