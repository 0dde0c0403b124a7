"""Adapters from trained models to the loop's planner and executor, for any simulator whose observations are
the per-frame records of the envs (``rgb``, ``depth``, ``segmentation``, ``intrinsic``, ``extrinsic``,
``qpos``, ``tcp_pose``).

- :class:`PolicyExecutor`: a :class:`~roboflow4d.policy.policy.FlowPolicy` acting on the last observations;
  without a plan (the loop's fallback) a flow policy uses its learned no-plan token.
- :class:`WorldModelPlanner`: RoboFlow4D on the last n frames and the task's instruction. Its 2D query points
  are chosen on the newest frame as in the flow data: gripper pixels (from segmentation and depth) spread
  over the gripper by farthest-point sampling; with the gripper out of view it plans without points.
"""

from __future__ import annotations

import numpy as np
import torch

from roboflow4d.data.tracks import query_points
from roboflow4d.model.planning import model_history
from roboflow4d.policy.data import resize_frames


def frame_query_points(frame: dict, link_seg_ids: np.ndarray, num_points: int,
                       rng: np.random.Generator) -> np.ndarray | None:
    """The planner's 2D query points (N, 2) on one observation, as in the flow data; None without gripper."""
    depth = frame["depth"].astype(np.float32) * 1e-3
    return query_points(frame["segmentation"], depth, frame["intrinsic"], frame["extrinsic"], link_seg_ids,
                        num_points, rng)



class PolicyExecutor:
    def __init__(self, policy, *, seed: int = 0):
        self.policy = policy
        self.obs_horizon = policy.config.obs_horizon
        self.generator = torch.Generator().manual_seed(seed)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def act(self, history: list[dict], plan: np.ndarray | None) -> np.ndarray:
        frames = model_history(list(history), self.obs_horizon)
        images = resize_frames(np.stack([f["rgb"] for f in frames]), self.policy.config.image_size)
        state = np.stack([np.concatenate([f["qpos"], f["tcp_pose"]]) for f in frames]).astype(np.float32)
        obs = {"images": images[None].float() / 255.0, "state": torch.from_numpy(state)[None]}
        if self.policy.flow is None:
            plan = None
        tensor_plan = None if plan is None else torch.from_numpy(np.array(plan, dtype=np.float32))[None]
        chunk = self.policy.act(obs, tensor_plan, allow_no_plan=True, generator=self.generator)
        return chunk[0].numpy()


class WorldModelPlanner:
    def __init__(self, model, instruction: str, link_seg_ids: np.ndarray, *, num_samples: int = 1,
                 steps: int | None = None, seed: int = 0):
        self.model, self.instruction = model, instruction
        self.link_seg_ids = link_seg_ids
        self.history = model.config.history
        # the loop then passes the episode's first observation as the oldest of history (see loop/runner.py)
        self.first_frame = model.config.history_first_frame
        self.num_samples, self.steps = num_samples, steps
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.last_query_points: np.ndarray | None = None  # (N, 2) of the last plan; None: planned without

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.rng = np.random.default_rng(seed)

    def query_points(self, frame: dict) -> np.ndarray | None:
        return frame_query_points(frame, self.link_seg_ids, self.model.config.num_points, self.rng)

    def camera(self, frame: dict) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The start frame's camera for a model that uses one (None: the model's training camera)."""
        if not self.model.config.uses_camera or "intrinsic" not in frame:
            return None
        return (torch.from_numpy(np.asarray(frame["intrinsic"], np.float32))[None],
                torch.from_numpy(np.asarray(frame["extrinsic"], np.float32))[None])

    def plan(self, history: list[dict]) -> np.ndarray:
        frames = model_history(list(history), self.history, self.first_frame)
        images = torch.from_numpy(np.stack([f["rgb"] for f in frames])).permute(0, 3, 1, 2).float() / 255.0
        uv = self.last_query_points = self.query_points(frames[-1])
        uv = None if uv is None else torch.from_numpy(uv)[None]
        plans = self.model.plan(images[None], [self.instruction], uv, num_samples=self.num_samples,
                                steps=self.steps, generator=self.generator, camera=self.camera(frames[-1]))
        return plans[0].numpy()
