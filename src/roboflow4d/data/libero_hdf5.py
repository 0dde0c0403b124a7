"""The official LIBERO demonstration files (``*_demo.hdf5``): read them, and write files in the same schema.

The schema is what LIBERO's own dataset script writes (``scripts/create_dataset.py`` of the benchmark):

``data`` attributes: ``env_name``, ``problem_info`` (JSON with ``problem_name``, ``domain_name`` and
``language_instruction``), ``env_args`` (JSON), ``bddl_file_name``, ``bddl_file_content``,
``macros_image_convention`` (robosuite's: ``"opengl"`` images are stored upside down), ``num_demos``, ``total``.

``data/demo_<i>``, T steps each:

=========================  ==================  =====================================================
``actions``                (T, 7) float        OSC delta pose (6) + gripper (-1 open, +1 close)
``states``                 (T, S) float        flattened MuJoCo states
``robot_states``           (T, 9) float        gripper qpos (2), end-effector position (3) and quaternion (4)
``rewards``, ``dones``     (T,) uint8          1 at the last step only
``obs/agentview_rgb``      (T, H, W, 3) uint8  front camera, in ``macros_image_convention``
``obs/eye_in_hand_rgb``    (T, H, W, 3) uint8  wrist camera, likewise
``obs/gripper_states``     (T, 2)              finger joint positions
``obs/joint_states``       (T, 7)              arm joint positions
``obs/ee_states``          (T, 6)              end-effector position + axis-angle
``obs/ee_pos``, ``ee_ori`` (T, 3) each         the two halves of ``ee_states``
``obs/*_depth``            (T, H, W, 1)        optional
=========================  ==================  =====================================================

with the attributes ``num_samples`` (T), ``model_file`` (the MuJoCo XML) and ``init_state`` (``states[0]``).
The proprioceptive ``obs`` datasets are absent from files made with ``--no-proprio``; the reader accepts that.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path

REQUIRED = ("actions", "states")
PER_STEP = ("actions", "states", "robot_states", "rewards", "dones")
CAMERAS = ("agentview_rgb", "eye_in_hand_rgb")
PROPRIO = ("gripper_states", "joint_states", "ee_states", "ee_pos", "ee_ori")


@dataclass
class LiberoFileInfo:
    """The ``data`` group's attributes."""

    env_name: str
    problem_info: dict
    bddl_file_name: str = ""
    bddl_file_content: str = ""
    env_args: dict = field(default_factory=dict)
    image_convention: str = "opengl"

    @property
    def instruction(self) -> str:
        return self.problem_info.get("language_instruction", "")


@dataclass
class LiberoDemo:
    actions: np.ndarray
    states: np.ndarray
    obs: dict[str, np.ndarray]
    robot_states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    model_file: str = ""

    def __len__(self) -> int:
        return len(self.actions)

    def image(self, camera: str, convention: str) -> np.ndarray:
        """A camera's frames (T, H, W, 3), upright whatever the file's image convention."""
        frames = self.obs[camera]
        return frames[:, ::-1] if convention == "opengl" else frames


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def read_info(path: str | Path) -> LiberoFileInfo:
    import h5py

    with h5py.File(path, "r") as f:
        return _info(f, path)


def _info(f, path) -> LiberoFileInfo:
    if "data" not in f:
        raise RoboFlow4DError(f"{path} is not a LIBERO demonstration file: it has no 'data' group")
    attrs = f["data"].attrs
    try:
        problem = json.loads(_text(attrs["problem_info"]))
    except KeyError as err:
        raise RoboFlow4DError(f"{path}: data.attrs lacks 'problem_info' (the task and its instruction)") from err
    env_args = json.loads(_text(attrs["env_args"])) if "env_args" in attrs else {}
    return LiberoFileInfo(env_name=_text(attrs.get("env_name", env_args.get("env_name", ""))), problem_info=problem,
                          bddl_file_name=_text(attrs.get("bddl_file_name", "")),
                          bddl_file_content=_text(attrs.get("bddl_file_content", "")), env_args=env_args,
                          image_convention=_text(attrs.get("macros_image_convention", "opengl")))


def demo_names(f) -> list[str]:
    """``demo_0``, ``demo_1``, ... in numeric order (not the file's alphabetical order)."""
    names = [n for n in f["data"] if n.startswith("demo_")]
    return sorted(names, key=lambda n: int(n.split("_", 1)[1]) if n.split("_", 1)[1].isdigit() else 1 << 30)


def read_demos(path: str | Path, *, images: bool = True) -> tuple[LiberoFileInfo, list[LiberoDemo]]:
    """Every demonstration of a LIBERO file; ``images=False`` skips the camera datasets (fast)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise RoboFlow4DError(f"{path}: no such LIBERO demonstration file")
    with h5py.File(path, "r") as f:
        info = _info(f, path)
        demos = [_read_demo(f["data"][name], f"{path}:data/{name}", images) for name in demo_names(f)]
    if not demos:
        raise RoboFlow4DError(f"{path} holds no demo_<i> groups under 'data'")
    return info, demos


def _read_demo(group, where: str, images: bool) -> LiberoDemo:
    missing = [k for k in REQUIRED if k not in group]
    if missing:
        raise RoboFlow4DError(f"{where} lacks {', '.join(missing)}: not the official LIBERO schema")
    steps = len(group["actions"])
    arrays = {k: np.asarray(group[k]) for k in PER_STEP if k in group}
    obs = {}
    if "obs" in group:
        for key in group["obs"]:
            if images or key not in CAMERAS and not key.endswith("_depth"):
                obs[key] = np.asarray(group["obs"][key])
    for key, value in [*arrays.items(), *((f"obs/{k}", v) for k, v in obs.items())]:
        if len(value) != steps:
            raise RoboFlow4DError(f"{where}/{key} has {len(value)} steps, actions have {steps}")
    return LiberoDemo(arrays["actions"], arrays["states"], obs, arrays.get("robot_states"), arrays.get("rewards"),
                      arrays.get("dones"), _text(group.attrs.get("model_file", "")))


def write_demos(path: str | Path, info: LiberoFileInfo, demos: list[LiberoDemo]) -> None:
    """Write demonstrations in the official schema, atomically (a half-written file never appears)."""
    import h5py

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = info.env_name
        data.attrs["problem_info"] = json.dumps(info.problem_info)
        data.attrs["env_args"] = json.dumps(info.env_args)
        data.attrs["bddl_file_name"] = info.bddl_file_name
        data.attrs["bddl_file_content"] = info.bddl_file_content
        data.attrs["macros_image_convention"] = info.image_convention
        for i, demo in enumerate(demos):
            group = data.create_group(f"demo_{i}")
            steps = len(demo)
            done = np.zeros(steps, np.uint8)
            done[-1] = 1
            group.create_dataset("actions", data=demo.actions)
            group.create_dataset("states", data=demo.states)
            group.create_dataset("rewards", data=done if demo.rewards is None else demo.rewards)
            group.create_dataset("dones", data=done if demo.dones is None else demo.dones)
            if demo.robot_states is not None:
                group.create_dataset("robot_states", data=demo.robot_states)
            obs = group.create_group("obs")
            for key, value in demo.obs.items():
                obs.create_dataset(key, data=value)
            group.attrs["num_samples"] = steps
            group.attrs["model_file"] = demo.model_file
            group.attrs["init_state"] = demo.states[0]
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = sum(len(d) for d in demos)
