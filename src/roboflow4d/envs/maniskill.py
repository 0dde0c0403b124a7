"""ManiSkill3 adapter: motion-planned demonstrations and ground-truth gripper state for flow data.

Everything that touches ManiSkill or SAPIEN lives here. Arrays handed out are NumPy, batch dimension removed.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import surface_samples
from roboflow4d.rendering import configure_vulkan

CAMERA = "base_camera"
# Links whose motion is tracked; the TCP is stored too, for checks and for policies.
GRIPPER_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
TCP_LINK = "panda_hand_tcp"
# Links that count as "gripper" in the segmentation image (the pads have no visual mesh of their own).
GRIPPER_SEG_LINKS = GRIPPER_LINKS + ("panda_leftfinger_pad", "panda_rightfinger_pad")

# Natural-language instructions (ManiSkill tasks carry none). Tasks listed here ship a Panda motion-planning
# solution in mani_skill.examples.motionplanning.panda.solutions.
INSTRUCTIONS = {
    "PushCube-v1": "push the cube to the goal region",
    "PickCube-v1": "pick up the cube and move it to the goal position",
    "StackCube-v1": "pick up the red cube and stack it on the green cube",
    "PullCube-v1": "pull the cube to the goal region",
    "LiftPegUpright-v1": "lift the peg and stand it upright",
    "PegInsertionSide-v1": "insert the peg into the hole in the box",
    "PlugCharger-v1": "plug the charger into the wall receptacle",
    "PlaceSphere-v1": "place the sphere into the bin",
    "PullCubeTool-v1": "use the tool to pull the cube closer",
    "StackPyramid-v1": "stack the cubes into a pyramid",
}
# The Panda without wrist camera where the task allows it (one third-person view is all that is rendered);
# these two tasks support only the wrist-camera variant. (The drawing tasks use a stick, not a gripper.)
_WRISTCAM_ONLY = ("PegInsertionSide-v1", "PlugCharger-v1")


def default_robot(env_id: str) -> str:
    return "panda_wristcam" if env_id in _WRISTCAM_ONLY else "panda"


def supported_env_ids() -> list[str]:
    return sorted(INSTRUCTIONS)


def check_env_id(env_id: str) -> None:
    if env_id not in INSTRUCTIONS:
        raise RoboFlow4DError(
            f"unknown or unsupported env id {env_id!r}: choose one with a Panda motion-planning solution: "
            + ", ".join(supported_env_ids())
        )


def resolve_sim_backend(backend: str) -> str:
    """``auto`` -> ``gpu`` where CUDA is visible, else ``cpu``; ``gpu`` without CUDA is refused."""
    if backend not in ("auto", "cpu", "gpu"):
        raise RoboFlow4DError(f"--sim-backend must be auto, cpu or gpu, got {backend!r}")
    import torch

    if backend == "gpu" and not torch.cuda.is_available():
        raise RoboFlow4DError("--sim-backend gpu needs a CUDA GPU and none is visible; use cpu (or auto)")
    if backend != "auto":
        return backend
    return "gpu" if torch.cuda.is_available() else "cpu"


def _solution(env_id: str):
    solutions = importlib.import_module("mani_skill.examples.motionplanning.panda.solutions")
    return getattr(solutions, "solve" + env_id.split("-")[0])


def make_env(env_id: str, *, render: bool, resolution: int = 128, sim_backend: str = "cpu",
             control_mode: str = "pd_joint_pos", robot: str = "auto", max_episode_steps: int | None = None,
             show_goal: bool = True):
    """A single ManiSkill env; with ``render`` the base camera gives RGB, depth and segmentation.

    ``robot="auto"`` is the Panda without wrist camera also for tasks whose default is ``panda_wristcam``
    (StackCube-v1): the same arm and gripper, without a camera that would double the rendering time.
    ``show_goal``: some tasks hide their goal marker from the cameras (PickCube-v1's green goal sphere) and
    hand its position to state-based agents instead; from RGB and text alone the goal would then be
    unknowable, so by default the marker is rendered like any other object.
    """
    check_env_id(env_id)
    robot = default_robot(env_id) if robot == "auto" else robot
    configure_vulkan()
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    kwargs: dict[str, Any] = dict(control_mode=control_mode, sim_backend=sim_backend, num_envs=1, robot_uids=robot)
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if render:
        kwargs.update(obs_mode="rgb+depth+segmentation",
                      sensor_configs=dict(width=resolution, height=resolution))
    else:
        kwargs.update(obs_mode="none")
    env = gym.make(env_id, **kwargs)
    env.unwrapped._roboflow4d_show_goal = show_goal  # reset_in_fresh_scene shows the markers again
    if show_goal:
        show_goal_markers(env)
    return env


def reset_in_fresh_scene(env, seed: int):
    """``env.reset(seed)`` in a freshly built scene (``reconfigure``), with the goal markers shown again where
    :func:`make_env` showed them (the rebuilt task hides them anew). Returns the reset's observation."""
    obs, _ = env.reset(seed=seed, options={"reconfigure": True})
    if getattr(env.unwrapped, "_roboflow4d_show_goal", False):
        show_goal_markers(env)
        obs = env.unwrapped.get_obs()
    return obs


GOAL_MARKERS = ("goal_site",)  # names of the goal markers that tasks hide from cameras


def show_goal_markers(env) -> list[str]:
    """Render the task's hidden goal markers in the cameras; the names of those shown."""
    u = env.unwrapped
    shown = []
    for obj in list(u._hidden_objects):
        if getattr(obj, "name", None) in GOAL_MARKERS:
            u._hidden_objects.remove(obj)
            obj.show_visual()
            shown.append(obj.name)
    return shown


class _ActionRecorder:
    """Wraps an env for the motion planner and keeps every action it sends."""

    def __init__(self, env):
        self._env = env
        self.actions: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, **kwargs):
        self.actions = []
        return self._env.reset(**kwargs)

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1).copy())
        return self._env.step(action)


def plan_demo(planning_env, seed: int) -> np.ndarray | None:
    """Run ManiSkill's motion-planning solution for one seed; the actions (T, A) if it succeeded, else None.
    The seed is planned in a freshly built scene: in a scene that ran other seeds before, the physics carries
    some of their state, and the plan changes with them (PickCube's seed 51 fails alone, succeeds after seeds
    0, 2, ..., 50), so that a demo would depend on which seeds were tried before it, and in which process."""
    env_id = planning_env.unwrapped.spec.id
    reset_in_fresh_scene(planning_env, seed)
    recorder = _ActionRecorder(planning_env)
    try:
        result = _solution(env_id)(recorder, seed=seed, debug=False, vis=False)
    except Exception:  # the planners raise on unreachable poses; that is a failed demo, not a crash
        return None
    if result == -1 or not bool(np.asarray(result[-1]["success"]).reshape(-1)[0]):
        return None
    return np.stack(recorder.actions)


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


@dataclass(frozen=True)
class GripperInfo:
    """Static facts about the gripper in one env: link names, segmentation ids, link-frame surface points."""

    links: tuple[str, ...]
    link_seg_ids: np.ndarray  # (L,) segmentation id of each tracked link
    gripper_seg_ids: np.ndarray  # ids that count as gripper pixels (links + pads)
    mesh_points: np.ndarray  # (L, M, 3) points on each link's visual mesh, in the link frame


def gripper_info(env, points_per_link: int, seed: int) -> GripperInfo:
    import sapien
    import trimesh
    from mani_skill.utils.geometry.trimesh_utils import get_render_shape_meshes

    robot = env.unwrapped.agent.robot
    rng = np.random.default_rng(seed)
    points = []
    for name in GRIPPER_LINKS:
        body = robot.links_map[name]._objs[0].entity.find_component_by_type(sapien.render.RenderBodyComponent)
        meshes = [m for shape in body.render_shapes for m in get_render_shape_meshes(shape)]
        points.append(surface_samples(trimesh.util.concatenate(meshes), points_per_link, rng))
    def seg_ids(names):
        return np.array([int(_np(robot.links_map[n].per_scene_id).reshape(-1)[0]) for n in names
                         if n in robot.links_map])  # some task variants of the Panda have no finger pads

    return GripperInfo(GRIPPER_LINKS, seg_ids(GRIPPER_LINKS), seg_ids(GRIPPER_SEG_LINKS), np.stack(points))


def link_poses(env) -> np.ndarray:
    """World poses (L+1, 4, 4) of the tracked gripper links, then the TCP link."""
    robot = env.unwrapped.agent.robot
    return np.stack([_np(robot.links_map[n].pose.to_transformation_matrix())[0]
                     for n in (*GRIPPER_LINKS, TCP_LINK)]).astype(np.float32)


def grasp_flags(env, info: dict | None = None) -> np.ndarray:
    """The task's own grasp flags now (its ``evaluate()`` keys that name a grasp, in their order: PickCube's
    ``is_grasped``, StackCube's ``is_cubeA_grasped``; none for PushCube), as a bool array: what the oracle
    compares to tell whether the expert's replay still describes the scene (:mod:`roboflow4d.loop.plan_error`).
    ``info``: the last ``step``'s, which holds them. Without it (just after a reset) every flag is False:
    nothing is held when an episode starts, and the task's contact query then still reads the contacts of
    whatever the scene did before the reset (a motion planner's solve, the last episode)."""
    if info is not None:
        return np.array([bool(_np(v).reshape(-1)[0]) for k, v in info.items() if "grasp" in k], dtype=bool)
    return np.zeros(sum("grasp" in k for k in env.unwrapped.evaluate()), dtype=bool)


def observe(env, obs) -> dict[str, np.ndarray]:
    """Everything recorded per observation frame, batch dimension removed."""
    u = env.unwrapped
    cam = obs["sensor_data"][CAMERA]
    param = obs["sensor_param"][CAMERA]
    robot = u.agent.robot
    qpos = _np(robot.get_qpos())[0]
    return {
        "rgb": _np(cam["rgb"])[0].astype(np.uint8),
        "depth": _np(cam["depth"])[0, ..., 0].astype(np.int16),
        "segmentation": _np(cam["segmentation"])[0, ..., 0].astype(np.int16),
        "intrinsic": _np(param["intrinsic_cv"])[0].astype(np.float32),
        "extrinsic": _np(param["extrinsic_cv"])[0].astype(np.float32),
        "qpos": qpos.astype(np.float32),
        "qvel": _np(robot.get_qvel())[0].astype(np.float32),
        "tcp_pose": _np(u.agent.tcp_pose.raw_pose)[0].astype(np.float32),
        "link_poses": link_poses(env),
        "finger_opening": np.float32(qpos[-2:].sum()),
    }


def replay(render_env, seed: int, actions: np.ndarray) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """Replay planned actions with rendering: per-frame records (T+1) and per-step success (T,). The scene is
    rebuilt first (``reconfigure``): a replay in a scene that ran other episodes before drifts by a fraction
    of a millimetre from one in a fresh scene, so without it a resumed collection would differ from an
    uninterrupted one."""
    obs = reset_in_fresh_scene(render_env, seed)
    frames = [observe(render_env, obs)]
    success = []
    for action in actions:
        obs, _, _, _, info = render_env.step(action[None])
        frames.append(observe(render_env, obs))
        success.append(bool(_np(info["success"]).reshape(-1)[0]))
    return frames, np.array(success, dtype=bool)
