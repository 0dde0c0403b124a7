"""``roboflow4d import --format tracks``: the official release's tracks files (``*_tracks.hdf5``) as episodes
whose gripper tracks are the file's own.

A file has the attributes ``task_text`` and ``image_key`` and one group ``data/<demo_id>`` per demo (attributes
``prompt``, ``has_tracks``, ``point_traj_units``, ``point_traj_coordinate_frame``) with ``frames_rgb`` (T, 3,
H, W), ``point_traj`` (T, N, 3, the tracker's own scale), optionally ``point_traj_metric`` (T, N, 3, metres),
``actions`` (T, A), ``robot_states`` (T, S) and the tracker's outputs, read by the start of their names:
``intrs*`` (intrinsics), ``extr*`` (world -> camera) or ``c2w*`` (camera -> world), ``depth*`` (metres),
``vis*`` (visibility).

The N tracked points become the episode's tracks as they are: each point is a "link" of its own whose pose is
a translation to where the point is at each frame, with one mesh point at its origin, so ``make-flows`` tracks
exactly the file's points. ``point_traj_metric`` is used where present; ``point_traj`` alone is scaled to
metres by the file's depth (the median ratio of measured depth to the points' depth in the camera), and
without depth the import refuses. Points in the camera frame (``point_traj_coordinate_frame`` "camera")
without an extrinsic take the first camera as the world frame. The robot state goes to ``qpos`` as it is
(its meaning is the recording's), the TCP pose to zeros: a policy trained on such episodes reads the state.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from roboflow4d.data.episodes import Episode
from roboflow4d.data.importing import episode_from_point_tracks
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import invert_pose, pixel_index, project


def _first(group: h5py.Group, prefix: str):
    name = next((k for k in sorted(group) if k.startswith(prefix)), None)
    return None if name is None else np.asarray(group[name][()])


def _per_frame(matrix: np.ndarray | None, t: int, shape: tuple[int, int]) -> np.ndarray | None:
    if matrix is None:
        return None
    matrix = matrix.reshape(-1, *matrix.shape[-2:])
    if matrix.shape[-2:] == (4, 4) and shape == (3, 4):
        matrix = matrix[:, :3]
    if matrix.shape[-2:] != shape:
        raise RoboFlow4DError(f"a camera matrix of shape {matrix.shape[-2:]}, expected {shape}")
    return np.repeat(matrix[:1], t, 0) if len(matrix) == 1 else matrix[:t]


def _metric_points(group: h5py.Group, name: str, intrinsic: np.ndarray, extrinsic: np.ndarray,
                   depth: np.ndarray | None) -> np.ndarray:
    if "point_traj_metric" in group:
        return np.asarray(group["point_traj_metric"][()], np.float64)
    points = np.asarray(group["point_traj"][()], np.float64)[: len(intrinsic)]  # the frames' own
    if str(group.attrs.get("point_traj_units", "")).lower() in ("m", "meter", "meters", "metre", "metres"):
        return points
    if depth is None:
        raise RoboFlow4DError(f"{name}: point_traj is in the tracker's own scale and the file has neither "
                              "point_traj_metric nor depth to scale it by: re-export the tracks with metric depth")
    uv, z = project(points, intrinsic, extrinsic)
    rows, cols, inside = pixel_index(uv, *depth.shape[1:])
    measured = depth[np.arange(len(points))[:, None], rows, cols]
    usable = inside & (z > 0) & (measured > 0)
    if usable.sum() < 10:
        raise RoboFlow4DError(f"{name}: too few tracked points land on measured depth to find the scale")
    scale = float(np.median(measured[usable] / z[usable]))
    return points * scale  # a scale about the tracker's camera: exact for camera-frame points


def episodes_from_tracks_file(path: str | Path, gripper_sign: float = 1.0) -> list[Episode]:
    """Every demo of a tracks file; ``gripper_sign``: +1 where a positive last action dimension opens."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise RoboFlow4DError(f"{path} is not a readable HDF5 tracks file ({err})") from err
    with f:
        if "data" not in f:
            raise RoboFlow4DError(f"{path} has no 'data' group: is it one of the release's *_tracks.hdf5 files?")
        task = str(f.attrs.get("task_text", ""))
        out = []
        for i, demo in enumerate(sorted(f["data"])):
            group = f["data"][demo]
            name = f"{path.name}/{demo}"
            if "point_traj" not in group and "point_traj_metric" not in group:
                raise RoboFlow4DError(f"{name} has no point_traj: track it with the release's tracker first")
            if "frames_rgb" not in group:
                raise RoboFlow4DError(f"{name} has no frames_rgb")
            rgb = np.asarray(group["frames_rgb"][()])
            rgb = np.moveaxis(rgb, 1, -1) if rgb.shape[1] == 3 else rgb
            t = len(rgb)
            intrinsic = _per_frame(_first(group, "intrs"), t, (3, 3))
            if intrinsic is None:
                raise RoboFlow4DError(f"{name} has no intrinsics (intrs*): the tracks cannot be put on its frames")
            extrinsic = _per_frame(_first(group, "extr"), t, (3, 4))
            c2w = _first(group, "c2w")
            if extrinsic is None and c2w is not None:
                extrinsic = np.stack([invert_pose(p)[:3] for p in _per_frame(c2w, t, (4, 4))])
            if extrinsic is None:
                if str(group.attrs.get("point_traj_coordinate_frame", "")).lower() != "camera":
                    raise RoboFlow4DError(f"{name}: world-frame tracks without an extrinsic (extr* or c2w*)")
                extrinsic = np.repeat(np.eye(4)[None, :3], t, 0)
            depth = _first(group, "depth")
            depth = None if depth is None else depth.reshape(t, *depth.shape[-2:]).astype(np.float32)
            points = _metric_points(group, name, intrinsic, extrinsic, depth)[:t]
            out.append(_episode(group, name, task, i, rgb, intrinsic, extrinsic, depth, points, gripper_sign))
        return out


def _episode(group, name, task, seed, rgb, intrinsic, extrinsic, depth, points, gripper_sign) -> Episode:
    t = len(points)
    actions = np.asarray(group["actions"][()], np.float32)[: t - 1] if "actions" in group else \
        np.zeros((t - 1, 1), np.float32)
    state = np.asarray(group["robot_states"][()], np.float32)[:t] if "robot_states" in group else \
        np.zeros((t, 1), np.float32)
    config = {"source": name, "tracks": "file", "metric": "point_traj_metric" in group}
    return episode_from_point_tracks(points.astype(np.float32), rgb, intrinsic, extrinsic, depth, state, actions,
                                     str(group.attrs.get("prompt", task)) or task, seed, gripper_sign, config)
