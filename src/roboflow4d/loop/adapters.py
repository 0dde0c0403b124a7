"""Adapters from trained models to the loop's planner and executor, for any simulator whose observations are
the per-frame records of the envs (``rgb``, ``depth``, ``segmentation``, ``intrinsic``, ``extrinsic``,
``qpos``, ``tcp_pose``).

- :class:`PolicyExecutor`: a :class:`~roboflow4d.policy.policy.FlowPolicy` acting on the last observations;
  without a plan (the loop's fallback) a flow policy uses its learned no-plan token.
- :class:`WorldModelPlanner`: RoboFlow4D on the last n frames and the task's instruction, in this process or
  behind ``roboflow4d serve``. Its 2D query points are chosen on the newest frame as in the flow data: gripper
  pixels (from segmentation and depth) spread over the gripper by farthest-point sampling; with the gripper
  out of view it plans without points.
"""

from __future__ import annotations

import numpy as np
import torch

from roboflow4d.data.tracks import query_points
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.plan_request import LocalPlanner, PlanRequest
from roboflow4d.model.planning import model_history
from roboflow4d.policy.data import resize_frames


def frame_query_points(frame: dict, link_seg_ids: np.ndarray, num_points: int,
                       rng: np.random.Generator) -> np.ndarray | None:
    """The planner's 2D query points (N, 2) on one observation, as in the flow data; None without gripper."""
    depth = frame["depth"].astype(np.float32) * 1e-3
    return query_points(frame["segmentation"], depth, frame["intrinsic"], frame["extrinsic"], link_seg_ids,
                        num_points, rng)



class PolicyExecutor:
    """A policy acting on the last observations and the task's ``instruction`` (what a language-conditioned
    policy reads); a wrist-camera policy reads each frame's ``wrist_rgb`` too."""

    def __init__(self, policy, *, instruction: str = "", seed: int = 0):
        self.policy = policy
        self.instruction = instruction
        self.obs_horizon = policy.config.obs_horizon
        self.generator = torch.Generator().manual_seed(seed)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def _views(self, frames: list[dict], key: str) -> torch.Tensor:
        if key not in frames[0]:
            raise RoboFlow4DError(f"the policy reads the wrist camera, the environment's frames have no {key!r}")
        return resize_frames(np.stack([f[key] for f in frames]), self.policy.config.image_size)[None].float() / 255.0

    def act(self, history: list[dict], plan: np.ndarray | None) -> np.ndarray:
        frames = model_history(list(history), self.obs_horizon)
        state = np.stack([np.concatenate([f["qpos"], f["tcp_pose"]]) for f in frames]).astype(np.float32)
        obs = {"images": self._views(frames, "rgb"), "state": torch.from_numpy(state)[None],
               "instruction": [self.instruction]}
        if self.policy.config.wrist_camera:
            obs["wrist_images"] = self._views(frames, "wrist_rgb")
        if self.policy.flow is None:
            plan = None
        tensor_plan = None if plan is None else torch.from_numpy(np.array(plan, dtype=np.float32))[None]
        chunk = self.policy.act(obs, tensor_plan, allow_no_plan=True, generator=self.generator)
        return chunk[0].numpy()


class WorldModelPlanner:
    """RoboFlow4D as the loop's planner. ``backend`` answers plan requests: a model in this process (wrapped in
    a :class:`~roboflow4d.model.plan_request.LocalPlanner`) or a :class:`~roboflow4d.serve.client.PlannerClient`
    of a ``roboflow4d serve``; both give the same plans for the same episode seed. ``snap`` (a goal model in
    this process): each plan ends at the goal the model reads (``eval --snap-goal``; a served model snaps
    when its server was started so)."""

    def __init__(self, backend, instruction: str, link_seg_ids: np.ndarray, *, num_samples: int = 1,
                 steps: int | None = None, seed: int = 0, snap: bool = False):
        self.backend = backend if hasattr(backend, "spec") else LocalPlanner(backend)
        self.spec = self.backend.spec
        self.instruction = instruction
        self.link_seg_ids = link_seg_ids
        self.history = self.spec.history
        # the loop then passes the episode's first observation as the oldest of history (see loop/runner.py)
        self.first_frame = self.spec.first_frame
        self.num_samples, self.steps, self.snap = num_samples, steps, snap
        self.reseed(seed)
        self.last_query_points: np.ndarray | None = None  # (N, 2) of the last plan; None: planned without

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)  # the query points' sampling
        self.noise_seeds = np.random.default_rng([seed, 1])  # one sampling-noise seed per plan

    def query_points(self, frame: dict) -> np.ndarray | None:
        return frame_query_points(frame, self.link_seg_ids, self.spec.num_points, self.rng)

    def request(self, history: list[dict]) -> PlanRequest:
        """The plan request of the current moment: the model's frames of ``history``, points on the newest."""
        frames = model_history(list(history), self.history, self.first_frame)
        uv = self.last_query_points = self.query_points(frames[-1])
        camera = frames[-1] if self.spec.uses_camera and "intrinsic" in frames[-1] else {}
        return PlanRequest(np.stack([f["rgb"] for f in frames]), self.instruction,
                           None if uv is None else np.asarray(uv, np.float32),
                           seed=int(self.noise_seeds.integers(2**63)), num_samples=self.num_samples, steps=self.steps,
                           intrinsic=_array_or_none(camera.get("intrinsic")),
                           extrinsic=_array_or_none(camera.get("extrinsic")))

    def plan(self, history: list[dict]) -> np.ndarray:
        if self.snap:
            return self.backend.plan(self.request(history), snap=True)
        return self.backend.plan(self.request(history))

    def close(self) -> None:
        if hasattr(self.backend, "close"):
            self.backend.close()


def _array_or_none(value) -> np.ndarray | None:
    return None if value is None else np.asarray(value, np.float32)
