"""World-model configuration and its named presets.

``cpu-tiny`` (the default) builds small DINOv2 / SigLIP encoders from ``transformers`` configs and trains
from scratch on a CPU. ``paper`` is the published model: DINOv2-base + SigLIP-base-patch16-224, width 768,
10 FlowDiT blocks, 12 heads, K = 20, N = 100 (~0.76B parameters).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from roboflow4d.config import config_from_dict
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.goal.config import GoalConfig, ReaderConfig, ReadoutConfig
from roboflow4d.model.migrations import migrate_model_v1

MODEL_CONFIG_VERSION = 2  # 2: the goal's options in one sub-config (goal), those no recipe kept removed

FLOW_SPACES = ("world", "camera")  # what the FlowDiT denoises: see model/flow_space.py


@dataclass(frozen=True)
class EncoderSize:
    """A transformer encoder built from a config when no pretrained weights are given."""

    hidden: int = 64
    layers: int = 2
    heads: int = 4
    patch: int = 8
    mlp_ratio: int = 2


@dataclass(frozen=True)
class DiffusionConfig:
    train_timesteps: int = 100
    beta_schedule: str = "linear"  # any diffusers beta_schedule
    beta_start: float = 1e-4
    beta_end: float = 0.1
    sampler: str = "ddim"  # "ddim" or "dpm" (DPM-Solver++)
    sample_steps: int = 10
    # "trailing": the first sampling step starts at the last training timestep (pure noise), which few-step
    # sampling needs; "leading" (diffusers' old default) starts lower and is much worse at 1-2 steps
    timestep_spacing: str = "trailing"
    # training timesteps are drawn uniformly from [train_t_min * train_timesteps, train_timesteps): a sampler
    # of few steps only ever evaluates the network at high noise, where the condition decides the flow
    train_t_min: float = 0.0
    cfg_scale: float = 0.0  # w in (1 + w) v_c - w v_uncond; 0 disables guidance
    p_uncond: float = 0.1  # condition dropout in training
    lambda_smooth: float = 1e-3
    lambda_align: float = 0.5
    charbonnier_eps: float = 1e-3
    # the loss weight of a point at a keyframe where the camera does not see it. 0 (the paper): a tracker's
    # hidden points are unreliable, so they are ignored; simulator tracks are exact hidden or not, and
    # horizon_l2 counts every point, so 1 trains on all of them
    hidden_weight: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.hidden_weight <= 1.0:
            raise RoboFlow4DError(f"hidden_weight must be in [0, 1], got {self.hidden_weight}")
        if self.timestep_spacing not in ("leading", "trailing", "linspace"):
            raise RoboFlow4DError("timestep_spacing must be leading, trailing or linspace, "
                                  f"got {self.timestep_spacing!r}")
        if self.sampler not in ("ddim", "dpm"):
            raise RoboFlow4DError(f"sampler must be 'ddim' or 'dpm', got {self.sampler!r}")
        if not 1 <= self.sample_steps <= self.train_timesteps:
            raise RoboFlow4DError(f"sample_steps must be in [1, {self.train_timesteps}], got {self.sample_steps}")
        if not 0.0 <= self.train_t_min < 1.0:
            raise RoboFlow4DError(f"train_t_min must be in [0, 1), got {self.train_t_min}")
        if not 0.0 <= self.p_uncond < 1.0:
            raise RoboFlow4DError(f"p_uncond must be in [0, 1), got {self.p_uncond}")


@dataclass(frozen=True)
class ModelConfig:
    """The world model. Saved as JSON with every checkpoint; a saved config of an older ``config_version``
    loads through :data:`MIGRATIONS`."""

    dim: int = 64  # C
    depth: int = 4  # FlowDiT blocks
    heads: int = 4
    mlp_ratio: int = 4
    num_points: int = 32  # N
    num_keyframes: int = 10  # K
    history: int = 2  # n
    # the oldest of the n frames is the episode's first (set from the flow file, make-flows --first-frame)
    history_first_frame: bool = False
    image_size: int = 64  # images are resized to this before the encoders
    num_local: int = 16  # context tokens L (the FlowDiT's cross-attention memory)
    num_3d_queries: int = 8
    resampler_blocks: int = 2
    teacher_dim: int = 64
    text_max_length: int = 32
    text_vocab_size: int = 258  # the byte tokenizer's; a pretrained SigLIP brings its own (32000 for base)
    vision: EncoderSize = field(default_factory=EncoderSize)  # DINOv2 (local patch tokens)
    siglip: EncoderSize = field(default_factory=EncoderSize)  # SigLIP (global image and text)
    vision_weights: str | None = None  # DINOv2 hub id or local folder; None: built from `vision`
    text_weights: str | None = None  # SigLIP hub id or local folder (text tower and global image tower)
    freeze_encoders: bool = False
    use_context_tokens: bool = True  # ablation switches
    use_query_points: bool = True
    use_alignment: bool = True
    point_fourier_bands: int = 0  # Fourier features of the query points' coordinates; 0: raw coordinates
    point_image_features: bool = False  # add the start frame's patch features sampled at each query point
    point_stats: bool = False  # give each query point the set's centroid and spread too
    # side, in input pixels, of the patch of the start frame's own pixels (before any resizing) that each
    # query point also sees, centred on it; 0: none
    point_crop: int = 0
    point_drop_prob: float = 0.3  # training: drop the query points so one model serves with and without
    # "world": the network denoises 3D positions (the paper); "camera": (pixel offset from the query point,
    # log depth) in the start camera, mapped back to the world for the plan (see model/flow_space.py)
    flow_space: str = "world"
    # the FlowDiT also cross-attends to the start frame's patch tokens with their image positions
    patch_memory: bool = False
    # training only: each sample's losses (the validation losses too) see a random subset of this many of
    # its N points, drawn anew every step; the FlowDiT attends across points, so a step's cost falls with
    # it. Planning still predicts all N. 0 (or >= N): every point
    train_points: int = 0
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    # keypoints of the start frame and the goal read from them (model/goal/); None: the paper's model
    goal: GoalConfig | None = None
    config_version: int = MODEL_CONFIG_VERSION

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise RoboFlow4DError(f"dim {self.dim} must be divisible by heads {self.heads}")
        if self.image_size % self.vision.patch or self.image_size % self.siglip.patch:
            raise RoboFlow4DError(f"image_size {self.image_size} must be a multiple of the encoder patch sizes")
        if self.flow_space not in FLOW_SPACES:
            raise RoboFlow4DError(f"flow_space must be one of {', '.join(FLOW_SPACES)}, got {self.flow_space!r}")
        if self.train_points < 0:
            raise RoboFlow4DError(f"train_points must be >= 0 (0: every point), got {self.train_points}")
        if self.goal is not None and self.flow_space != "world":
            raise RoboFlow4DError("a goal (keypoints) needs flow_space 'world' (its points are normalised like "
                                  "world positions)")
        if self.goal is not None and self.goal.reader is not None and self.history < 2:
            raise RoboFlow4DError(f"the goal reader reads the oldest history frame: it needs history >= 2, got "
                                  f"{self.history}")

    @property
    def uses_camera(self) -> bool:
        """Whether the model needs the start frame's camera (it keeps its training camera for when none is
        given): camera-space flows and a goal's keypoints do."""
        return self.flow_space == "camera" or self.goal is not None

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        return config_from_dict(cls, data, MIGRATIONS)


MIGRATIONS = {1: migrate_model_v1}  # config_version -> the function that turns its dict into the next one's


PRESETS = {
    # one sampling step (from pure noise, trailing spacing) is both the fastest and, for these small models,
    # the most accurate plan: see docs/results/flow_model.md
    "cpu-tiny": ModelConfig(point_fourier_bands=6, point_image_features=True, point_stats=True,
                            patch_memory=True,
                            diffusion=DiffusionConfig(sample_steps=1, train_t_min=0.9)),
    "paper": ModelConfig(
        dim=768, depth=10, heads=12, num_points=100, num_keyframes=20, history=4, image_size=224,
        num_local=16, num_3d_queries=8, resampler_blocks=3, teacher_dim=2048, text_max_length=64,
        text_vocab_size=32000,
        vision=EncoderSize(hidden=768, layers=12, heads=12, patch=14, mlp_ratio=4),
        siglip=EncoderSize(hidden=768, layers=12, heads=12, patch=16, mlp_ratio=4),
        freeze_encoders=True, point_drop_prob=0.3,
        diffusion=DiffusionConfig(sample_steps=20, cfg_scale=2.0, p_uncond=0.2),
    ),
}


_CPU_TINY = PRESETS["cpu-tiny"]
# The recipes of docs/recipes.md: cpu-tiny with a goal read from keypoints, 16 of the 32 points per step.
PRESETS["stack-goal"] = _CPU_TINY.replace(train_points=16, goal=GoalConfig(keypoints=8, image_size=128))
PRESETS["pick-goal"] = _CPU_TINY.replace(train_points=16, goal=GoalConfig(
    keypoints=8, image_size=128, keypoint_heights=True, glimpse=15, teacher_forcing=1.0, teacher_error=2.0,
    reader=ReaderConfig(offset=(0.0145, 0.0087, 0.0715), start_head=True,
                        readout=ReadoutConfig(glimpse_spread=1.5, fallback_peak=0.25))))


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise RoboFlow4DError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
