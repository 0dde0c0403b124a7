"""``roboflow4d import --format lerobot``: the episodes of a LeRobotDataset v3 as recordings
(:class:`~roboflow4d.data.importing.RecordedDemo`). Frames and states share a row, so they are aligned by
the rows' timestamps; the joint positions are columns of a state feature, the gripper command one column of
the action (or another feature), and the camera calibration comes from ``--calibration`` or, failing that,
from the dataset's own ``observation.camera.intrinsic`` / ``extrinsic`` features (as ``export`` writes them;
most LeRobot datasets have none, and then 3D gripper tracks cannot be made: the error says so)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roboflow4d.data.importing import RecordedDemo, read_calibration
from roboflow4d.data.lerobot import LeRobotDataset
from roboflow4d.errors import RoboFlow4DError

INTRINSIC_KEY, EXTRINSIC_KEY = "observation.camera.intrinsic", "observation.camera.extrinsic"


def parse_slice(text: str) -> slice:
    try:
        start, _, stop = text.partition(":")
        return slice(int(start) if start else None, int(stop) if stop else None)
    except ValueError as err:
        raise RoboFlow4DError(f"a column range is START:STOP (e.g. 0:9), got {text!r}") from err


def lerobot_recordings(root: str | Path, *, camera: str | None = None, state_key: str = "observation.state",
                       joints: str = ":", gripper_key: str = "action", gripper_index: int = -1,
                       calibration: str | Path | None = None):
    """(count, a generator of the dataset's episodes as recordings), every choice checked up front."""
    data = LeRobotDataset(root)
    if camera is None:
        if not data.video_keys:
            raise RoboFlow4DError(f"{root} has no video feature: a recording needs its camera's frames")
        camera = data.video_keys[0]
    if camera not in data.video_keys:
        known = ", ".join(data.video_keys) or "none"
        raise RoboFlow4DError(f"{root} has no camera {camera!r}; its cameras are {known}")
    for key in (state_key, gripper_key):
        if key not in data.features:
            raise RoboFlow4DError(f"{root} has no feature {key!r}; its features are {', '.join(data.features)}")
    if calibration is not None:
        fixed = read_calibration(calibration)
    elif INTRINSIC_KEY in data.features and EXTRINSIC_KEY in data.features:
        fixed = None
    else:
        raise RoboFlow4DError(f"{root} holds no camera calibration for {camera}: 3D gripper tracks need one. Give "
                              "--calibration FILE.json with 'intrinsic' (3x3, pixels of the video) and 'extrinsic' "
                              "(robot base -> camera, OpenCV)")
    columns = parse_slice(joints)

    def recordings():
        for position in range(data.num_episodes):
            episode = data.episode(position)
            f = episode.features
            intrinsic, extrinsic = fixed if fixed is not None else (f[INTRINSIC_KEY][0], f[EXTRINSIC_KEY][0][:3])
            times = f["timestamp"].reshape(-1).astype(np.float64)
            yield RecordedDemo(f"{Path(root).name}/episode {episode.index}", episode.tasks[0] if episode.tasks else "",
                               episode.videos[camera], times, np.asarray(intrinsic, np.float64),
                               np.asarray(extrinsic, np.float64), f[state_key][:, columns].astype(np.float64), times,
                               f[gripper_key][:, gripper_index].astype(np.float64),
                               actions=f["action"].astype(np.float32) if "action" in f else None)

    return data.num_episodes, recordings()
