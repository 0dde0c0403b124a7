"""The closed loop on ManiSkill3: :class:`ManiSkillLoopEnv`, one rendered env (base camera RGB, depth,
segmentation) in the demos' control mode; observations are the per-frame records of
:func:`roboflow4d.envs.maniskill.observe`; success is the task's own criterion. The planner and executor
that run in it (and in LIBERO's) are in :mod:`roboflow4d.loop.adapters`."""

from __future__ import annotations

import numpy as np

from roboflow4d.envs.maniskill import INSTRUCTIONS, _np, grasp_flags, gripper_info, make_env, observe


def is_milestone(key: str) -> bool:
    """The task's own boolean evaluation flags that mark progress (PickCube's ``is_grasped``, StackCube's
    ``is_cubeA_on_cubeB``): not success or failure themselves, and not the "static" ones, true at rest."""
    return key not in ("success", "fail") and "static" not in key


class ManiSkillLoopEnv:
    def __init__(self, env_id: str, *, resolution: int = 128, max_steps: int = 100, sim_backend: str = "cpu"):
        self.env_id = env_id
        self.env = make_env(env_id, render=True, resolution=resolution, sim_backend=sim_backend,
                            max_episode_steps=max_steps)
        self.instruction = INSTRUCTIONS[env_id]
        self._gripper = None
        self._reached: dict[str, bool] = {}

    def reset(self, seed: int) -> dict:
        obs, _ = self.env.reset(seed=seed)
        if self._gripper is None:
            self._gripper = gripper_info(self.env, points_per_link=1, seed=0)
        self._reached = {}
        return self._observe(obs)

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32)[None])
        for key in filter(is_milestone, info):
            value = _np(info[key])
            if value.dtype == bool and value.size == 1:
                self._reached[key] = self._reached.get(key, False) or bool(value.reshape(-1)[0])
        return self._observe(obs, info), bool(_np(info["success"]).reshape(-1)[0])

    def _observe(self, obs, info: dict | None = None) -> dict:
        """The frame record, with the task's grasp flags (privileged; for the oracle's reference only: neither
        the planner nor the policy reads them); ``info``: the step's, which already holds them."""
        return {**observe(self.env, obs), "grasp_flags": grasp_flags(self.env, info)}

    def milestones(self) -> dict[str, bool]:
        """Each milestone flag of the task (:func:`is_milestone`): whether it was true at any step since
        the last reset."""
        return dict(self._reached)

    def tcp_position(self, obs: dict) -> np.ndarray:
        return obs["tcp_pose"][:3]

    @property
    def link_seg_ids(self) -> np.ndarray:
        return self._gripper.link_seg_ids

    def close(self) -> None:
        self.env.close()


