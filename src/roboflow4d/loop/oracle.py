"""The oracle planner: the expert's own future gripper flow, for the upper-bound arm of the closed loop.

A policy trained with ``--flow oracle`` learned from the ground-truth flows of the demonstrations. In the
loop there is no ground truth, so this planner makes one. At each episode's reset it runs ManiSkill's
motion-planning solution for the same seed, in a state-only copy of the task (privileged: the simulator
state, not the camera). It replays that solution and keeps the gripper links' poses, the TCP position,
the finger opening and the atomic segments (cut at gripper command changes, as the flow data is).

A plan for the current observation:

1. The query points are picked on the newest frame as :class:`~roboflow4d.loop.maniskill.WorldModelPlanner`
   picks them, then back-projected to 3D and attached to the gripper link under each one.
2. The expert frame that matches the robot's current state best is found: the nearest TCP position, plus
   the difference in finger opening, both in metres.
3. The plan is where those link-attached points go in the expert's replay, from that frame to the end of
   its atomic segment, at the flow data's keyframe times.

So the oracle tells the policy where the expert's gripper goes next, from wherever the policy has got to.
A seed the motion planner cannot solve, or a frame without the gripper in view, is a planner fault: the
loop falls back and counts it.
"""

from __future__ import annotations

import numpy as np

from roboflow4d.config import FlowConfig
from roboflow4d.data.segments import atomic_segments, gripper_signal, keyframe_times
from roboflow4d.envs.maniskill import _np, grasp_flags, link_poses, make_env, plan_demo
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import backproject, invert_pose, transform_each
from roboflow4d.loop.adapters import frame_query_points


class ExpertReplay:
    """The motion-planned solution of one seed, replayed without rendering."""

    def __init__(self, link_poses: np.ndarray, tcp: np.ndarray, opening: np.ndarray,
                 segments: list[tuple[int, int]], grasps: np.ndarray | None = None):
        self.link_poses = link_poses  # (T+1, L, 4, 4) world poses of GRIPPER_LINKS
        self.tcp = tcp  # (T+1, 3)
        self.opening = opening  # (T+1,) finger opening, metres
        self.segments = segments  # inclusive frame ranges of the atomic tasks
        self.grasps = grasps  # (T+1, G) the task's grasp flags (grasp_flags), if recorded

    @classmethod
    def solve(cls, env, seed: int, segment_config) -> ExpertReplay | None:
        actions = plan_demo(env, seed)
        if actions is None:
            return None
        env.reset(seed=seed)
        robot = env.unwrapped.agent.robot

        def record(info=None):
            poses = link_poses(env)  # the gripper links, then the TCP
            return (poses[:-1], poses[-1, :3, 3], float(_np(robot.get_qpos())[0, -2:].sum()),
                    grasp_flags(env, info))

        frames = [record()]
        for action in actions:
            frames.append(record(env.step(action[None])[-1]))
        poses, tcp, opening, grasps = zip(*frames, strict=True)
        poses, tcp, opening = (np.asarray(x, dtype=np.float32) for x in (poses, tcp, opening))
        segments = atomic_segments(gripper_signal(actions[:, -1]), segment_config)
        return cls(poses, tcp, opening, segments, np.asarray(grasps, dtype=bool))

    def match(self, tcp: np.ndarray, opening: float) -> int:
        """The expert frame nearest to a robot state (TCP position and finger opening, metres)."""
        cost = np.linalg.norm(self.tcp - tcp, axis=-1) + np.abs(self.opening - opening)
        return int(np.argmin(cost))

    def remaining_segment(self, frame: int, min_frames: int = 3) -> tuple[int, int]:
        """From ``frame`` to the end of its atomic segment; the next segment when fewer than ``min_frames``
        remain (a plan that ends where the gripper already is would only trigger another replan)."""
        for i, (s, e) in enumerate(self.segments):
            if s <= frame <= e:
                if e - frame < min_frames and i + 1 < len(self.segments):
                    return self.segments[i + 1]
                return frame, e
        last = self.segments[-1][1]
        return min(frame, last), last


class OraclePlanner:
    def __init__(self, env_id: str, link_seg_ids: np.ndarray, *, num_points: int, num_keyframes: int,
                 flow: FlowConfig | None = None, seed: int = 0):
        self.env = make_env(env_id, render=False, sim_backend="cpu")
        self.link_seg_ids = np.asarray(link_seg_ids)
        self.num_points, self.num_keyframes = num_points, num_keyframes
        self.flow = flow or FlowConfig()
        self.expert: ExpertReplay | None = None
        self.rng = np.random.default_rng(seed)
        self._seed: int | None = None  # the seed the expert was solved for
        self.last_segment: int | None = None  # the expert's atomic task (its index) the last plan was cut from
        # whether the robot held what the expert held at the frame the last plan was cut from (the task's
        # grasp flags agree); None where the frame carries no grasp flags
        self.last_grasp_agrees: bool | None = None

    def reseed(self, seed: int) -> None:
        """A new episode on ``seed``: solve it with the motion planner (once, when several wrappers share this
        oracle and each reseeds it)."""
        self.rng = np.random.default_rng(seed)
        if seed != self._seed:
            self.expert = ExpertReplay.solve(self.env, seed, self.flow.segments)
            self._seed = seed

    def plan(self, history: list[dict], uv: np.ndarray | None = None) -> np.ndarray:
        """The expert's plan from the newest frame of ``history``, for the query points ``uv`` (N, 2) on it
        (default: picked as the world model's planner picks them)."""
        if self.expert is None:
            raise RoboFlow4DError(f"no expert plan for seed {self._seed}: the motion planner did not solve it")
        frame = history[-1]
        if uv is None:
            uv = frame_query_points(frame, self.link_seg_ids, self.num_points, self.rng)
        if uv is None:
            raise RoboFlow4DError("the gripper is not in view: no query points for the oracle plan")
        cols, rows = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        depth = frame["depth"][rows, cols].astype(np.float32) * 1e-3
        world = backproject(rows, cols, depth, frame["intrinsic"], frame["extrinsic"])
        seg = frame["segmentation"][rows, cols]
        link = np.array([int(np.flatnonzero(self.link_seg_ids == s)[0]) for s in seg])
        local = transform_each(world, invert_pose(frame["link_poses"][link]))  # each point in its link's frame
        start = self.expert.match(frame["tcp_pose"][:3], float(frame["finger_opening"]))
        self.last_grasp_agrees = self.grasp_agrees(frame, start)
        s, e = self.expert.remaining_segment(start)
        self.last_segment = [end for _, end in self.expert.segments].index(e)
        times = keyframe_times(s, e, self.num_keyframes, self.flow.gamma, self.flow.keyframe_warp)
        points = transform_each(local, self.expert.link_poses[times][:, link])  # (K, N, 3)
        return points.transpose(1, 0, 2)[None].astype(np.float32)

    def grasp_agrees(self, frame: dict, expert_frame: int) -> bool | None:
        """Whether the task's grasp flags in ``frame`` are the expert's at ``expert_frame``; None where either
        lacks them. The match is by the robot's state alone, so after a grasp that failed the closed gripper
        matches the expert's carry while the cube is still on the table: there the flags disagree, and the
        expert's plan is no reference for what the robot should do."""
        if "grasp_flags" not in frame or self.expert is None or self.expert.grasps is None:
            return None
        here, expert = np.asarray(frame["grasp_flags"], bool), self.expert.grasps[expert_frame]
        if here.shape != expert.shape:
            raise RoboFlow4DError(f"the frame has {here.size} grasp flags, the expert's replay {expert.size}: they "
                                  "must come from the same task")
        return bool((here == expert).all())

    def close(self) -> None:
        if self.env is not None:  # shared by wrappers that each close it
            self.env.close()
            self.env = None
