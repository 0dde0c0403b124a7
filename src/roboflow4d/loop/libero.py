"""The closed loop on LIBERO: one task's scene behind the loop's environment interface.

Episode seed ``i`` is the benchmark's initial state ``i`` of the task (0..49). Observations are
:class:`~roboflow4d.envs.libero.LazyFrame` records: the agentview is rendered only for the frames that the
policy or the planner read (the last ``obs_horizon`` frames when a new chunk is needed, the planner's history
when a plan is asked for), so an episode costs a fraction of rendering every step, and sees the same images.
The planner and executor adapters of :mod:`roboflow4d.loop.maniskill` work unchanged on these frames.
"""

from __future__ import annotations

import numpy as np

from roboflow4d.envs.libero import LiberoScene


class LiberoLoopEnv:
    def __init__(self, env_id: str, *, resolution: int = 128, wrist: bool = False):
        self.env_id = env_id
        self.scene = LiberoScene(env_id, resolution=resolution, wrist=wrist)
        self.instruction = self.scene.task.instruction
        self.link_seg_ids = self.scene.link_seg_ids

    def reset(self, seed: int) -> dict:
        self.scene.reset(seed)
        return self.scene.observe()

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        success = self.scene.step(action)
        return self.scene.observe(), success

    def tcp_position(self, obs: dict) -> np.ndarray:
        return obs["tcp_pose"][:3]

    def close(self) -> None:
        self.scene.close()
