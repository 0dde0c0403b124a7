"""``roboflow4d export --format lerobot``: episodes (and their flow plans) as a LeRobotDataset v3.

One row per executed step t (the T observations before each of the T actions): the camera as a video
(``observation.images.CAMERA``), ``observation.state`` (joint positions, then the TCP pose: the state the
policies here read), ``action``, the camera's ``observation.camera.intrinsic`` (3 x 3, pixels) and
``observation.camera.extrinsic`` (3 x 4, world -> camera, OpenCV), so that the flows can be projected, and,
given a flow file made from the same demos, ``observation.flow_plan`` (N x K x 3, metres, world frame): the
flow sample of the newest atomic segment that started at or before t and has not ended, with
``observation.flow_plan_valid`` false where none covers t (its plan is then zeros). Policies trained in
other frameworks can read the plans as one more observation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.flow_file import open_flow_file
from roboflow4d.data.lerobot import EpisodeToWrite, write_lerobot
from roboflow4d.errors import RoboFlow4DError

STATE_NAMES_TCP = ["tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz"]


def plans_per_frame(flows: Path, names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per episode file stem: (plans (T', N, K, 3), valid (T',)) for frames 0 .. the last sample's end."""
    with open_flow_file(flows) as f:
        flow_names = [Path(n.decode() if isinstance(n, bytes) else str(n)).name for n in f["episode_names"][()]]
        episode, start, end = f["episode"][()], f["start_t"][()], f["keyframe_t"][:, -1]
        flow = f["flow"][()].astype(np.float32)
    missing = [n for n in names if n not in flow_names]
    if missing:
        raise RoboFlow4DError(f"{flows} has no flows of {len(missing)} of these demos (e.g. {missing[0]}): make the "
                              "flow file from the same demo folder")
    out = {}
    for e, name in enumerate(flow_names):
        samples = np.flatnonzero(episode == e)
        if not len(samples):
            continue
        length = int(end[samples].max()) + 1
        plans = np.zeros((length, *flow.shape[1:]), np.float32)
        valid = np.zeros(length, bool)
        for i in samples[np.argsort(start[samples], kind="stable")]:  # a later start overwrites: the newest
            plans[start[i]: end[i] + 1] = flow[i]
            valid[start[i]: end[i] + 1] = True
        out[name] = (plans, valid)
    return out


def export_lerobot(demos: str | Path, out: str | Path, *, flows: str | Path | None = None, fps: float = 20.0,
                   codec: str = "libx264", progress: bool = True) -> Path:
    files = episode_files(demos)
    plans = plans_per_frame(Path(flows), [f.stem for f in files]) if flows is not None else None
    episodes, features = [], None
    for path in tqdm(files, desc="export", disable=not progress):
        ep = read_episode(path)
        t = ep.num_steps
        camera = f"observation.images.{ep.camera}"
        state = np.concatenate([ep.frames["qpos"], ep.frames["tcp_pose"]], axis=1)[:t].astype(np.float32)
        values = {"observation.state": state, "action": ep.actions.astype(np.float32),
                  "observation.camera.intrinsic": ep.frames["intrinsic"][:t].astype(np.float32),
                  "observation.camera.extrinsic": ep.frames["extrinsic"][:t].astype(np.float32)}
        if plans is not None:
            plan, valid = plans[path.stem]
            full = np.zeros((t, *plan.shape[1:]), np.float32)
            mask = np.zeros(t, bool)
            n = min(t, len(plan))
            full[:n], mask[:n] = plan[:n], valid[:n]
            values["observation.flow_plan"], values["observation.flow_plan_valid"] = full, mask[:, None]
        spec = _features(ep, camera, values)
        if features is None:
            features = spec
        elif spec != features:
            raise RoboFlow4DError(f"{path} differs from the first episode in {_first_difference(features, spec)}: "
                                  "export demos of one robot, camera and resolution together")
        episodes.append(EpisodeToWrite(ep.instruction, values, {camera: ep.frames["rgb"][:t]}))
    return write_lerobot(out, episodes, fps=fps, features=features, robot_type="panda", codec=codec)


def _features(ep, camera: str, values: dict[str, np.ndarray]) -> dict[str, dict]:
    h, w = ep.frames["rgb"].shape[1:3]
    joints = ep.frames["qpos"].shape[1]
    spec = {camera: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]},
            "observation.state": {"dtype": "float32", "shape": [joints + 7],
                                  "names": [f"qpos_{i}" for i in range(joints)] + STATE_NAMES_TCP},
            "action": {"dtype": "float32", "shape": [ep.actions.shape[1]],
                       "names": [f"{ep.control_mode}_{i}" for i in range(ep.actions.shape[1])]},
            "observation.camera.intrinsic": {"dtype": "float32", "shape": [3, 3], "names": None},
            "observation.camera.extrinsic": {"dtype": "float32", "shape": [3, 4], "names": None}}
    if "observation.flow_plan" in values:
        n, k = values["observation.flow_plan"].shape[1:3]
        spec["observation.flow_plan"] = {"dtype": "float32", "shape": [n, k, 3],
                                         "names": ["points", "keyframes", "xyz"]}
        spec["observation.flow_plan_valid"] = {"dtype": "bool", "shape": [1], "names": None}
    return spec


def _first_difference(a: dict, b: dict) -> str:
    return next((key for key in sorted(set(a) | set(b)) if a.get(key) != b.get(key)), "?")
