"""LIBERO demonstrations: the scripted expert's rollouts as episodes, the official-schema file, and the import
of official LIBERO demonstration files.

A demo of seed ``s`` starts from a placement drawn from the task's own initial-state distribution with seed
``s`` (not from the benchmark's 50 evaluation states, so that an evaluation never starts where a training
demo did). The expert runs without rendering; its simulator states are then rendered one by one, which
gives exactly the frames a rendering rollout would have seen. Besides the episode files, each collect writes
``<task name>_demo.hdf5`` in the official LIBERO schema (:mod:`roboflow4d.data.libero_hdf5`): actions,
simulator states and proprioception, without camera images. LIBERO's own dataset script makes its image
observations the same way, by replaying the states; :func:`import_libero_file` does that for any file of
this schema, the official datasets included.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from roboflow4d.config import CollectConfig
from roboflow4d.data.episodes import Episode, read_episode, stack_frames, write_episode
from roboflow4d.data.libero_hdf5 import LiberoDemo, LiberoFileInfo, read_demos, write_demos
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import output_folder


def render_states(scene, states: np.ndarray) -> list[dict]:
    """Frame records of a sequence of simulator states (rendered; the scene is left at the last state)."""
    frames = []
    for state in states:
        scene.set_state(state)
        frames.append(scene.observe(lazy=False))
    return frames


def _episode(scene, config: CollectConfig, seed: int, actions: np.ndarray, states: np.ndarray,
             success: np.ndarray, mesh_points: np.ndarray) -> Episode:
    from roboflow4d.envs import libero

    return Episode(
        env_id=config.env_id, seed=seed, instruction=scene.task.instruction, control_mode=libero.CONTROL_MODE,
        sim_backend="mujoco", links=libero.GRIPPER_LINKS, link_seg_ids=scene.link_seg_ids,
        gripper_seg_ids=scene.link_seg_ids, frames=stack_frames(render_states(scene, states)),
        mesh_points=mesh_points, actions=actions.astype(np.float32), success=success.astype(bool),
        config_json=json.dumps(dataclasses.asdict(config)), gripper_sign=libero.GRIPPER_SIGN,
        sim_states=states, camera=libero.CAMERA,
    )


class LiberoSource:
    """Scripted-expert demonstrations of one LIBERO task (the interface of ``collect.ManiSkillSource``)."""

    sim_backend = "mujoco"

    def __init__(self, config: CollectConfig):
        from roboflow4d.envs.libero import LiberoScene

        self.config = config
        self.scene = LiberoScene(config.env_id, resolution=config.resolution, wrist=config.wrist)
        self.mesh_points = self.scene.gripper_mesh_points(config.mesh_points_per_link, seed=0)

    def episode(self, seed: int) -> Episode | str:
        from roboflow4d.envs.libero_expert import GRASP_VARIANTS, run_expert

        for variant in GRASP_VARIANTS:
            self.scene.reset_random(seed)
            rollout = run_expert(self.scene, max_steps=self.scene.task.max_steps, config=variant)
            if rollout.succeeded:
                break
        else:
            return "plan"
        return _episode(self.scene, self.config, seed, rollout.actions, rollout.states, rollout.success,
                        self.mesh_points)

    def close(self) -> None:
        self.scene.close()


def _axis_angle_from_wxyz(quat: np.ndarray) -> np.ndarray:
    w = np.clip(quat[..., :1], -1.0, 1.0)
    xyz = quat[..., 1:]
    angle = 2 * np.arccos(w)
    sin = np.sqrt(np.maximum(1 - w * w, 1e-12))
    return np.where(sin > 1e-6, xyz / sin * angle, 0.0)


def official_demo(episode: Episode) -> LiberoDemo:
    """One episode in the official schema (T steps: the states and observations before each action)."""
    if episode.sim_states is None:
        raise RoboFlow4DError(f"episode {episode.seed} has no simulator states: not a LIBERO episode")
    return _official(episode.frames["qpos"], episode.frames["tcp_pose"], episode.actions, episode.sim_states)


def rollout_demo(scene, actions: np.ndarray, states: np.ndarray) -> LiberoDemo:
    """An expert rollout in the official schema, without rendering anything (proprioception only)."""
    proprio = []
    for state in states:
        scene.set_state(state)
        proprio.append(scene.proprio())
    frames = stack_frames(proprio)
    return _official(frames["qpos"], frames["tcp_pose"], actions, states)


def _official(qpos: np.ndarray, tcp: np.ndarray, actions: np.ndarray, states: np.ndarray) -> LiberoDemo:
    steps = len(actions)
    qpos, tcp = qpos[:steps], tcp[:steps]
    ee_ori = _axis_angle_from_wxyz(tcp[:, 3:])
    quat_xyzw = np.concatenate([tcp[:, 4:], tcp[:, 3:4]], axis=1)
    obs = {"gripper_states": qpos[:, 7:9], "joint_states": qpos[:, :7], "ee_pos": tcp[:, :3], "ee_ori": ee_ori,
           "ee_states": np.concatenate([tcp[:, :3], ee_ori], axis=1)}
    done = np.zeros(steps, np.uint8)
    done[-1] = 1
    return LiberoDemo(actions=np.asarray(actions, np.float64), states=states[:steps], obs=obs,
                      robot_states=np.concatenate([qpos[:, 7:9], tcp[:, :3], quat_xyzw], axis=1),
                      rewards=done, dones=done)


def official_info(task) -> LiberoFileInfo:
    return LiberoFileInfo(
        env_name="", problem_info={"problem_name": task.name, "language_instruction": task.instruction,
                                   "domain_name": task.suite},
        bddl_file_name=str(Path(task.suite) / task.bddl_file.name), bddl_file_content=task.bddl_file.read_text(),
        env_args={"env_name": task.name, "type": 1, "env_kwargs": {"controller": "OSC_POSE"}},
    )


def write_official_file(out_dir: Path, task, episode_paths: list[Path]) -> Path | None:
    """``<task name>_demo.hdf5`` in the official schema from the kept episodes (no images: see module doc)."""
    if not episode_paths:
        return None
    demos = [official_demo(read_episode(p, images=False)) for p in episode_paths]
    path = out_dir / f"{task.name}_demo.hdf5"
    write_demos(path, official_info(task), demos)
    return path


def import_libero_file(path: str | Path, env_id: str, out_dir: str | Path, *, resolution: int = 128,
                       mesh_points_per_link: int = 256, progress: bool = True) -> list[Path]:
    """Episodes (``episode_<i>.h5``, i = demo index) from a LIBERO demonstration file, by replaying its states:
    each frame is rendered from ``states[t]``; the last frame is the simulator one step after the last state
    with the last action. The file's own images, if any, are not used (depth, segmentation and camera
    parameters are needed as well)."""
    from roboflow4d.envs.libero import LiberoScene

    info, demos = read_demos(path, images=False)
    out_dir = Path(out_dir)
    output_folder(out_dir)
    scene = LiberoScene(env_id, resolution=resolution)
    if info.instruction and info.instruction != scene.task.instruction:
        raise RoboFlow4DError(f"{path} holds demos of {info.instruction!r}, but {env_id} is "
                              f"{scene.task.instruction!r}: pass the matching --env")
    config = CollectConfig(env_id=env_id, resolution=resolution, mesh_points_per_link=mesh_points_per_link)
    mesh_points = scene.gripper_mesh_points(mesh_points_per_link, seed=0)
    written = []
    try:
        for i, demo in enumerate(tqdm(demos, desc="import", disable=not progress)):
            scene.env.reset()
            scene.set_state(demo.states[-1])
            scene.step(demo.actions[-1])
            states = np.concatenate([demo.states, scene.get_state()[None]])
            success = np.zeros(len(demo), bool)
            success[-1] = scene.success()
            episode = _episode(scene, config, i, np.asarray(demo.actions), states, success, mesh_points)
            from roboflow4d.data.episodes import episode_path

            written.append(episode_path(out_dir, i))
            write_episode(written[-1], episode)
    finally:
        scene.close()
    return written
