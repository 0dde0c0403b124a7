"""One demonstration episode on disk: an HDF5 file per episode, written atomically.

Schema (``schema_version`` 1). T actions, T+1 observation frames, L tracked gripper links, camera H x W:

===========================  =====================  ==========================================================
dataset                      shape, dtype           meaning
===========================  =====================  ==========================================================
``obs/rgb``                  (T+1, H, W, 3) uint8   base camera image
``obs/depth``                (T+1, H, W) int16      depth along the optical axis, millimetres (0 = no depth)
``obs/segmentation``         (T+1, H, W) int16      per-pixel segmentation id (see ``link_seg_ids``)
``obs/wrist_rgb``            (T+1, H, W, 3) uint8   optional: the wrist camera's image (LIBERO, collect --wrist)
``camera/intrinsic``         (T+1, 3, 3) float32    OpenCV intrinsics K
``camera/extrinsic``         (T+1, 3, 4) float32    world -> camera, OpenCV convention
``proprio/qpos``             (T+1, J) float32       joint positions (last two: fingers)
``proprio/qvel``             (T+1, J) float32       joint velocities
``proprio/tcp_pose``         (T+1, 7) float32       TCP position and quaternion (w, x, y, z), world frame
``proprio/finger_opening``   (T+1,) float32         distance between the fingers, metres
``gripper/link_poses``       (T+1, L+1, 4, 4) f32   world poses of ``links`` then the TCP link
``gripper/mesh_points``      (L, M, 3) float32      points on each link's visual mesh, link frame
``actions``                  (T, A) float32         commanded actions (``control_mode``)
``gripper_command``          (T,) float32           ``gripper_sign`` x last action dimension: > 0 open, < 0 close
``success``                  (T,) bool              the task's own success after each step
``sim/states``               (T+1, S) float64       optional: flattened simulator states (LIBERO / MuJoCo)
===========================  =====================  ==========================================================

Attributes: ``schema_version``, ``env_id``, ``seed``, ``instruction``, ``control_mode``, ``sim_backend``,
``camera``, ``links`` (names), ``link_seg_ids`` (L,), ``gripper_seg_ids``, ``config`` (collect config JSON),
``gripper_sign`` (+1 where a positive last action dimension opens the gripper, as in ManiSkill; -1 where it
closes it, as in LIBERO / robosuite; absent means +1). The world frame is the simulator's (the ManiSkill
tables put the Panda's base at x = -0.615 m), MuJoCo's world in LIBERO, and the robot's base frame for
recordings imported without a simulator (``roboflow4d import``: no segmentation, ``gripper_seg_ids`` empty).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path

SCHEMA_VERSION = 1
DEPTH_UNIT = 0.001  # metres per stored depth unit

_FRAME_KEYS = {
    "obs/rgb": "rgb",
    "obs/depth": "depth",
    "obs/segmentation": "segmentation",
    "camera/intrinsic": "intrinsic",
    "camera/extrinsic": "extrinsic",
    "proprio/qpos": "qpos",
    "proprio/qvel": "qvel",
    "proprio/tcp_pose": "tcp_pose",
    "proprio/finger_opening": "finger_opening",
    "gripper/link_poses": "link_poses",
}
_IMAGE_KEYS = ("obs/rgb", "obs/depth", "obs/segmentation", "obs/wrist_rgb")
_OPTIONAL_KEYS = {"obs/wrist_rgb": "wrist_rgb"}  # stored when the frames hold it (LIBERO, collect --wrist)


@dataclass
class Episode:
    """A demonstration in memory; field shapes as in the module docstring."""

    env_id: str
    seed: int
    instruction: str
    control_mode: str
    sim_backend: str
    links: tuple[str, ...]
    link_seg_ids: np.ndarray
    gripper_seg_ids: np.ndarray
    frames: dict[str, np.ndarray]  # keyed by the short names of _FRAME_KEYS, each (T+1, ...)
    mesh_points: np.ndarray
    actions: np.ndarray
    success: np.ndarray
    config_json: str = "{}"
    gripper_sign: float = 1.0
    sim_states: np.ndarray | None = None
    camera: str = "base_camera"

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def gripper_command(self) -> np.ndarray:
        """(T,) > 0 open, < 0 close, whatever the simulator's convention."""
        return self.gripper_sign * self.actions[:, -1]

    @property
    def depth_m(self) -> np.ndarray:
        return self.frames["depth"].astype(np.float32) * DEPTH_UNIT

    def link_pose(self, name: str) -> np.ndarray:
        """(T+1, 4, 4) world pose of a tracked link or the TCP link (its name is last in the stored order)."""
        names = (*self.links, "tcp")
        if name not in names:
            raise RoboFlow4DError(f"no link {name!r} in episode; links are {names}")
        return self.frames["link_poses"][:, names.index(name)]


def stack_frames(frames: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([f[key] for f in frames]) for key in frames[0]}


def write_episode(path: str | Path, episode: Episode) -> None:
    """Write atomically: the file appears complete under its name, or not at all."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update(
            schema_version=SCHEMA_VERSION, env_id=episode.env_id, seed=episode.seed,
            instruction=episode.instruction, control_mode=episode.control_mode,
            sim_backend=episode.sim_backend, camera=episode.camera, links=list(episode.links),
            link_seg_ids=episode.link_seg_ids, gripper_seg_ids=episode.gripper_seg_ids,
            config=episode.config_json, gripper_sign=float(episode.gripper_sign),
        )
        if episode.sim_states is not None:
            f["sim/states"] = episode.sim_states
        for key, short in {**_FRAME_KEYS, **_OPTIONAL_KEYS}.items():
            if short not in episode.frames and key in _OPTIONAL_KEYS:
                continue
            data = episode.frames[short]
            if key in _IMAGE_KEYS:
                f.create_dataset(key, data=data, compression="gzip", compression_opts=4,
                                 chunks=(1, *data.shape[1:]))
            else:
                f.create_dataset(key, data=data)
        f["gripper/mesh_points"] = episode.mesh_points
        f["actions"] = episode.actions
        f["gripper_command"] = episode.gripper_command
        f["success"] = episode.success


def _remake(path: Path | str) -> str:
    """What to do about a damaged episode file."""
    return f"delete {path} and re-run `roboflow4d collect` on its folder to remake it"


def read_episode(path: str | Path, *, images: bool = True) -> Episode:
    """Read and validate one episode file; a damaged file raises an error that names it and the fix."""
    path = Path(path)
    fix = _remake(path)
    try:
        with h5py.File(path, "r") as f:
            version = int(f.attrs.get("schema_version", -1))
            if version != SCHEMA_VERSION:
                raise RoboFlow4DError(
                    f"{path}: episode schema_version {version}, this roboflow4d reads {SCHEMA_VERSION}; {fix}"
                )
            names = {**_FRAME_KEYS, **{k: v for k, v in _OPTIONAL_KEYS.items() if k in f}}
            frames = {short: f[k][()] for k, short in names.items() if images or k not in _IMAGE_KEYS}
            episode = Episode(
                env_id=str(f.attrs["env_id"]), seed=int(f.attrs["seed"]),
                instruction=str(f.attrs["instruction"]), control_mode=str(f.attrs["control_mode"]),
                sim_backend=str(f.attrs["sim_backend"]), links=tuple(str(x) for x in f.attrs["links"]),
                link_seg_ids=np.asarray(f.attrs["link_seg_ids"]),
                gripper_seg_ids=np.asarray(f.attrs["gripper_seg_ids"]),
                frames=frames, mesh_points=f["gripper/mesh_points"][()], actions=f["actions"][()],
                success=f["success"][()], config_json=str(f.attrs.get("config", "{}")),
                gripper_sign=float(f.attrs.get("gripper_sign", 1.0)),
                sim_states=f["sim/states"][()] if "sim/states" in f else None,
                camera=str(f.attrs.get("camera", "base_camera")),
            )
    except RoboFlow4DError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise RoboFlow4DError(f"{path} is not a readable roboflow4d episode ({err}); {fix}") from err
    _validate(episode, path, fix)
    return episode


def episode_task(path: str | Path) -> tuple[str, str]:
    """An episode file's task, (env_id, instruction), read from its attributes alone."""
    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs["env_id"]), str(f.attrs["instruction"])
    except (OSError, KeyError) as err:
        raise RoboFlow4DError(f"{path} is not a readable roboflow4d episode ({err}); {_remake(path)}") from err


def _validate(ep: Episode, path: Path, fix: str) -> None:
    t1 = ep.num_steps + 1
    bad = [name for name, arr in ep.frames.items() if arr.shape[0] != t1]
    if ep.success.shape != (ep.num_steps,):
        bad.append("success")
    if ep.frames["link_poses"].shape[1:] != (len(ep.links) + 1, 4, 4):
        bad.append("link_poses")
    if ep.mesh_points.shape[0] != len(ep.links):
        bad.append("mesh_points")
    if ep.sim_states is not None and len(ep.sim_states) != t1:
        bad.append("sim/states")
    if bad:
        raise RoboFlow4DError(f"{path}: inconsistent lengths in {', '.join(bad)} (truncated?); {fix}")
    if not np.isfinite(ep.frames["link_poses"]).all():
        raise RoboFlow4DError(f"{path}: non-finite link poses; {fix}")


def episode_path(out_dir: Path, seed: int) -> Path:
    return out_dir / f"episode_{seed:06d}.h5"


def episode_files(demo_dir: str | Path) -> list[Path]:
    """The finished episode files of a demo folder, in seed order."""
    demo_dir = Path(demo_dir)
    if not demo_dir.is_dir():
        raise RoboFlow4DError(f"demo folder {demo_dir} does not exist: run `roboflow4d collect --out {demo_dir}`")
    files = sorted(demo_dir.glob("episode_*.h5"))
    if not files:
        raise RoboFlow4DError(f"no episode_*.h5 files in {demo_dir}: run `roboflow4d collect --out {demo_dir}`")
    return files


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(H, W) of an episode file's images, read from its metadata alone; None for a file that cannot be read
    or has no images (:func:`read_episode` names what is wrong with it)."""
    try:
        with h5py.File(path, "r") as f:
            return tuple(f["obs/rgb"].shape[1:3]) if "obs/rgb" in f else None
    except OSError:
        return None
