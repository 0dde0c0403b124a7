"""Shared test helpers: tiny configs, batches and cameras, built the same way by every test that needs them.

(Not a test file: pytest collects nothing here. Test files import from it, never from each other.)
"""

import dataclasses

import numpy as np
import torch

from roboflow4d.model.config import DiffusionConfig, EncoderSize, ModelConfig
from roboflow4d.model.flow_space import normalised_intrinsic
from roboflow4d.model.goal.config import GoalConfig, ReaderConfig
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.policy.config import ActionDiffusionConfig, PolicyConfig

TINY = ModelConfig(dim=32, depth=2, heads=2, num_points=6, num_keyframes=5, history=2, image_size=32,
                   num_local=4, num_3d_queries=2, resampler_blocks=1, teacher_dim=8, text_max_length=16,
                   vision=EncoderSize(hidden=32, layers=1, heads=2, patch=8),
                   siglip=EncoderSize(hidden=32, layers=1, heads=2, patch=8),
                   point_fourier_bands=2, point_image_features=True, point_stats=True,
                   diffusion=DiffusionConfig(sample_steps=4))

def tiny_batch(b=3, config=TINY, seed=0):
    g = torch.Generator().manual_seed(seed)
    n, k = config.num_points, config.num_keyframes
    return {"images": torch.rand(b, config.history, 3, 48, 48, generator=g),
            "instruction": ["push the cube to the goal region"] * b,
            "query_uv": torch.rand(b, n, 2, generator=g) * 48,
            "flow": torch.randn(b, n, k, 3, generator=g) * 0.1, "visibility": torch.ones(b, n, k),
            "teacher": torch.randn(b, config.teacher_dim, generator=g)}

INTRINSIC = np.array([[64.0, 0, 64], [0, 60, 50], [0, 0, 1]], np.float32)  # a 128 x 96 image
EXTRINSIC = np.array([[0, 1, 0, 0], [0.78086877, 0, -0.62469506, 0.14055645],
                      [-0.62469506, 0, -0.78086877, 0.6559298]], np.float32)

def camera_pair(b):
    k = normalised_intrinsic(torch.from_numpy(INTRINSIC), (96, 128))
    return k.expand(b, 3, 3), torch.from_numpy(EXTRINSIC).expand(b, 3, 4)

def model_with_camera(config: ModelConfig) -> RoboFlow4D:
    """A model of config (seed 0) given the test camera and flow statistics, as training would."""
    torch.manual_seed(0)
    model = RoboFlow4D(config)
    k, e = camera_pair(1)
    model.set_camera(k[0], e[0], torch.full((2,), 0.5))
    model.set_statistics(torch.tensor([0.0, 0.0, 0.05]), torch.tensor([0.1, 0.1, 0.05]))
    return model

def open_gates(model: RoboFlow4D) -> RoboFlow4D:
    """The model with its FlowDiT's zero-initialised gates opened, so the memory and condition reach the plan."""
    for layer in (model.dit.out, model.dit.out_modulation[1], *(b.modulation[1] for b in model.dit.blocks)):
        torch.nn.init.normal_(layer.weight, std=0.3)
        torch.nn.init.normal_(layer.bias, std=0.3)
    return model.eval()

GOAL_TINY = TINY.replace(patch_memory=True, point_drop_prob=0.0,
                         goal=GoalConfig(keypoints=3, image_size=32, lambda_goal=0.5))

# glimpses taken exactly at the goal's pixel in training (no jitter), so that losses can be checked by hand
READER_TINY = GOAL_TINY.replace(goal=dataclasses.replace(GOAL_TINY.goal, glimpse=5,
                                                         reader=ReaderConfig(glimpse_jitter=0.0)))

def reader_config(**changes) -> ModelConfig:
    """READER_TINY with its reader's options changed."""
    return READER_TINY.replace(goal=dataclasses.replace(
        READER_TINY.goal, reader=dataclasses.replace(READER_TINY.goal.reader, **changes)))

START_TINY = reader_config(start_head=True)

TINY_POLICY = PolicyConfig(obs_horizon=2, pred_horizon=8, action_horizon=4, action_dim=3, state_dim=5, image_size=32,
                           vision_dim=16, num_points=6, num_keyframes=4, flow_dim=16, unet_dims=(16, 32),
                           unet_groups=4, dit_dim=32, dit_depth=2, dit_heads=2,
                           diffusion=ActionDiffusionConfig(train_timesteps=50, sample_steps=5))

def policy_obs(b=2, config=TINY_POLICY, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"images": torch.rand(b, config.obs_horizon, 3, 40, 40, generator=g),
            "state": torch.randn(b, config.obs_horizon, config.state_dim, generator=g)}

def policy_plan(b=2, config=TINY_POLICY, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, config.num_points, config.num_keyframes, 3, generator=g) * 0.1
