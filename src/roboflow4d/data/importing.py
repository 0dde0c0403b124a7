"""Demonstrations recorded without a simulator -> episodes, ready for ``make-flows`` and ``train-policy``.

Every source (a plain folder, a LeRobot dataset) is first read into a :class:`RecordedDemo`: frames with
their timestamps, the joint positions and gripper command with theirs, and the camera calibration. Then
:func:`episode_from_recording` aligns them by time (joint positions interpolated at each frame's time, the
gripper command and actions held from the newest sample at or before it), resizes the images with their
intrinsics, and makes the gripper's 3D tracks by forward kinematics (:class:`~roboflow4d.data.robot.
RobotModel`): the gripper links' poses in the robot's base frame, which is the episode's world frame, and
points on their meshes. Without segmentation, a point is visible where it projects into the image in front
of the camera and, where the frame has depth, at the measured depth.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from roboflow4d.data.episodes import DEPTH_UNIT, Episode
from roboflow4d.data.robot import RobotModel
from roboflow4d.errors import RoboFlow4DError

IMPORT_TRACK_SOURCE = "urdf"  # the episode's config records how its tracks were made


@dataclasses.dataclass
class RecordedDemo:
    name: str
    instruction: str
    rgb: np.ndarray  # (F, H, W, 3) uint8
    frame_times: np.ndarray  # (F,) seconds
    intrinsic: np.ndarray  # (3, 3) pixels, for images of this H x W
    extrinsic: np.ndarray  # (3, 4) robot base -> camera, OpenCV
    joints: np.ndarray | None  # (S, J) joint positions, in the robot model's joint order; None: track the video
    state_times: np.ndarray  # (S,) seconds
    gripper: np.ndarray  # (S,) the gripper command as recorded
    depth_m: np.ndarray | None = None  # (F, H, W) float32 metres, 0 = none
    actions: np.ndarray | None = None  # (S, A) the commanded actions as recorded; None: next joints + gripper
    control_mode: str = "pd_joint_pos"
    mask: np.ndarray | None = None  # (H, W) bool: the gripper in the first frame (tracks from the video)


@dataclasses.dataclass(frozen=True)
class ImportSettings:
    gripper_open: str = "positive"  # which sign of the recorded gripper command opens the gripper
    image_size: tuple[int, int] | None = None  # (width, height) to resize to; None: as recorded
    mesh_points_per_link: int = 256
    seed: int = 0

    def __post_init__(self):
        if self.gripper_open not in ("positive", "negative"):
            raise RoboFlow4DError(f"--gripper-open is 'positive' or 'negative', got {self.gripper_open!r}")

    @property
    def gripper_sign(self) -> float:
        """The episode's ``gripper_sign``: +1 where a positive command opens the gripper."""
        return 1.0 if self.gripper_open == "positive" else -1.0


def _check(demo: RecordedDemo) -> None:
    f, s = len(demo.rgb), len(demo.state_times)
    where = f"{demo.name}: "
    if demo.rgb.ndim != 4 or demo.rgb.shape[-1] != 3 or demo.rgb.dtype != np.uint8:
        raise RoboFlow4DError(where + f"frames must be (F, H, W, 3) uint8 RGB, got {demo.rgb.dtype} {demo.rgb.shape}")
    if f < 2:
        raise RoboFlow4DError(where + f"{f} frame(s): an episode needs at least two")
    if len(demo.frame_times) != f:
        raise RoboFlow4DError(where + f"{f} frames but {len(demo.frame_times)} frame timestamps")
    if (demo.joints is not None and len(demo.joints) != s) or len(demo.gripper) != s:
        raise RoboFlow4DError(where + f"{s} state timestamps but {len(demo.gripper)} gripper commands"
                              + ("" if demo.joints is None else f" and {len(demo.joints)} joint states")
                              + ": give one of each per state")
    if demo.joints is None and (demo.mask is None or demo.depth_m is None):
        raise RoboFlow4DError(where + "no joint states: tracks then come from the video, which needs mask.png (the "
                              "gripper in the first frame) and depth; or give joints.npy and --urdf")
    if demo.mask is not None and demo.mask.shape != demo.rgb.shape[1:3]:
        raise RoboFlow4DError(where + f"the mask is {demo.mask.shape}, the frames {demo.rgb.shape[1:3]}")
    if demo.actions is not None and len(demo.actions) != s:
        raise RoboFlow4DError(where + f"{len(demo.actions)} actions for {s} states: give one per state")
    for name, times in (("frame", demo.frame_times), ("state", demo.state_times)):
        if not np.all(np.diff(times) > 0):
            raise RoboFlow4DError(where + f"{name} timestamps must increase strictly")
    first, last = demo.state_times[0], demo.state_times[-1]
    if first > demo.frame_times[0] + 1e-6 or last < demo.frame_times[-1] - 1e-6:
        raise RoboFlow4DError(where + f"the states ({first:g}-{last:g} s) do not cover the frames "
                              f"({demo.frame_times[0]:g}-{demo.frame_times[-1]:g} s): trim the frames to the "
                              "recorded states")
    if demo.intrinsic.shape != (3, 3) or demo.extrinsic.shape not in ((3, 4), (4, 4)):
        raise RoboFlow4DError(where + "the calibration needs a 3x3 intrinsic and a 3x4 (or 4x4) extrinsic")
    if demo.depth_m is not None and demo.depth_m.shape != demo.rgb.shape[:3]:
        raise RoboFlow4DError(where + f"depth {demo.depth_m.shape} does not match the frames {demo.rgb.shape[:3]}")


def align(values: np.ndarray, times: np.ndarray, at: np.ndarray, *, interpolate: bool) -> np.ndarray:
    """``values`` sampled at ``times``, read at ``at``: linearly interpolated, or the newest at or before."""
    if interpolate:
        return np.stack([np.interp(at, times, values[:, j]) for j in range(values.shape[1])], 1)
    index = np.clip(np.searchsorted(times, at + 1e-9, side="right") - 1, 0, len(times) - 1)
    return values[index]


def resize_images(rgb: np.ndarray, depth: np.ndarray | None, intrinsic: np.ndarray,
                  size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Frames (and depth, nearest) resized to ``size`` (width, height), the intrinsic scaled to match."""
    h, w = rgb.shape[1:3]
    if size is None or tuple(size) == (w, h):
        return rgb, depth, intrinsic.astype(np.float32)
    from PIL import Image

    new_w, new_h = size
    rgb = np.stack([np.asarray(Image.fromarray(f).resize((new_w, new_h), Image.BILINEAR)) for f in rgb])
    if depth is not None:
        depth = np.stack([np.asarray(Image.fromarray(d).resize((new_w, new_h), Image.NEAREST)) for d in depth])
    scale = np.diag([new_w / w, new_h / h, 1.0])
    return rgb, depth, (scale @ intrinsic).astype(np.float32)


def _tcp_pose(poses: np.ndarray) -> np.ndarray:
    import trimesh.transformations as tf

    quats = np.stack([tf.quaternion_from_matrix(p) for p in poses])  # (w, x, y, z)
    return np.concatenate([poses[:, :3, 3], quats], 1).astype(np.float32)


def episode_from_recording(demo: RecordedDemo, robot: RobotModel | None, settings: ImportSettings,
                           seed: int) -> Episode:
    _check(demo)
    at = demo.frame_times
    gripper = align(demo.gripper[:, None], demo.state_times, at, interpolate=False)[:, 0]
    joints = None if demo.joints is None else align(demo.joints, demo.state_times, at, interpolate=True)
    if demo.actions is not None:
        actions = align(demo.actions, demo.state_times, at, interpolate=False)[:-1]
    elif joints is not None:  # absolute joint targets: the next frame's joints, then the gripper command
        actions = np.concatenate([joints[1:], gripper[:-1, None]], 1)
    else:
        actions = gripper[:-1, None]
    rgb, depth, intrinsic = resize_images(demo.rgb, demo.depth_m, demo.intrinsic, settings.image_size)
    extrinsic = np.asarray(demo.extrinsic, np.float32)[:3]
    f = len(rgb)
    rng = np.random.default_rng([settings.seed, seed])
    config = {"source": demo.name, **dataclasses.asdict(settings)}
    if joints is None:  # path (c): follow the masked gripper pixels through the video
        from roboflow4d.data.video_tracks import lk_tracks

        mask = resize_mask(demo.mask, rgb.shape[1:3])
        points, _, _ = lk_tracks(rgb, depth, np.repeat(intrinsic[None], f, 0), np.repeat(extrinsic[None], f, 0),
                                 mask, rng)
        return episode_from_point_tracks(points, rgb, intrinsic, extrinsic, depth, np.zeros((f, 1), np.float32),
                                         actions, demo.instruction, seed, settings.gripper_sign,
                                         {**config, "tracks": "video"}, control_mode=demo.control_mode)
    if robot is None:
        raise RoboFlow4DError(f"{demo.name}: joint states need the robot's kinematics: give --urdf, --gripper-links "
                              "and --tcp-link")
    poses = robot.link_poses(joints)  # (F, L+1, 4, 4): gripper links then the TCP, base frame
    qvel = np.zeros_like(joints)
    qvel[1:] = np.diff(joints, axis=0) / np.diff(at)[:, None]
    origins = poses[:, :-1, :3, 3]
    opening = np.linalg.norm(origins[:, -1] - origins[:, -2], axis=-1) if origins.shape[1] >= 2 else np.zeros(f)
    config.update(tracks=IMPORT_TRACK_SOURCE, urdf=robot.path.name, links=robot.links, tcp_link=robot.tcp_link,
                  joint_names=robot.joint_names)
    return _recorded_episode(f"import:{robot.path.stem}", rgb, depth, intrinsic, extrinsic, robot.links, poses,
                             robot.mesh_points(settings.mesh_points_per_link, rng), joints, qvel,
                             _tcp_pose(poses[:, -1]), opening, actions, demo.instruction, seed,
                             settings.gripper_sign, config, demo.control_mode)


def episode_from_point_tracks(points: np.ndarray, rgb: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray,
                              depth_m: np.ndarray | None, state: np.ndarray, actions: np.ndarray, instruction: str,
                              seed: int, gripper_sign: float, config: dict, *,
                              control_mode: str = "recorded") -> Episode:
    """An episode whose tracks are given points (F, N, 3): each point is a "link" of its own, posed by a
    translation to where the point is, with one mesh point at its origin, so make-flows tracks exactly them;
    the "TCP" is their centre. ``intrinsic`` (3, 3) or (F, 3, 3), ``extrinsic`` (3, 4) or (F, 3, 4)."""
    f, n = points.shape[:2]
    poses = np.tile(np.eye(4, dtype=np.float32), (f, n + 1, 1, 1))
    poses[:, :n, :3, 3] = points
    poses[:, n, :3, 3] = points.mean(1)
    tcp = np.zeros((f, 7), np.float32)
    tcp[:, :3], tcp[:, 3] = points.mean(1), 1.0
    return _recorded_episode(f"import:{config.get('tracks', 'points')}", rgb, depth_m, intrinsic, extrinsic,
                             [f"point_{j}" for j in range(n)], poses, np.zeros((n, 1, 3), np.float32), state,
                             np.zeros_like(state), tcp, np.zeros(f), actions, instruction, seed, gripper_sign,
                             config, control_mode)


def _recorded_episode(env_id: str, rgb, depth_m, intrinsic, extrinsic, links, link_poses, mesh_points, qpos, qvel,
                      tcp_pose, opening, actions, instruction: str, seed: int, gripper_sign: float, config: dict,
                      control_mode: str) -> Episode:
    """An episode recorded without a simulator: no segmentation (``gripper_seg_ids`` empty), the camera per
    frame, ``link_poses`` (F, L+1, 4, 4) of ``links`` then the TCP."""
    f = len(rgb)

    def per_frame(m):
        m = np.asarray(m, np.float32)
        return np.repeat(m[None], f, 0) if m.ndim == 2 else m[:f]

    frames = {"rgb": rgb.astype(np.uint8), "depth": _depth_units(depth_m, rgb.shape[:3]),
              "segmentation": np.zeros(rgb.shape[:3], np.int16), "intrinsic": per_frame(intrinsic),
              "extrinsic": per_frame(np.asarray(extrinsic)[..., :3, :]), "qpos": np.asarray(qpos, np.float32),
              "qvel": np.asarray(qvel, np.float32), "tcp_pose": np.asarray(tcp_pose, np.float32),
              "finger_opening": np.asarray(opening, np.float32), "link_poses": np.asarray(link_poses, np.float32)}
    return Episode(env_id=env_id, seed=seed, instruction=instruction, control_mode=control_mode, sim_backend="none",
                   links=tuple(links), link_seg_ids=np.arange(1, len(links) + 1, dtype=np.int64),
                   gripper_seg_ids=np.zeros(0, np.int64), frames=frames, mesh_points=mesh_points,
                   actions=np.asarray(actions, np.float32), success=np.zeros(f - 1, bool),
                   config_json=json.dumps(config), gripper_sign=gripper_sign)


def resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if mask.shape == tuple(shape):
        return mask.astype(bool)
    from PIL import Image

    return np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize(shape[::-1], Image.NEAREST)) > 127


def _depth_units(depth: np.ndarray | None, shape) -> np.ndarray:
    if depth is None:
        return np.zeros(shape, np.int16)
    mm = np.round(np.nan_to_num(depth, nan=0.0) / DEPTH_UNIT)
    return np.where((mm > 0) & (mm < 32767), mm, 0).astype(np.int16)


# ---- a plain folder ------------------------------------------------------------------------------------------

FOLDER_LAYOUT = """a recording folder holds: instruction.txt; calibration.json ({"intrinsic": 3x3, "extrinsic": \
3x4 or 4x4 robot base -> camera, OpenCV}); rgb/*.png (or rgb.mp4); optionally depth/*.png (uint16, mm) or \
depth/*.npy (float32, m); joints.npy (S, J), or mask.png (the gripper in the first frame, with depth: tracks from \
the video); gripper.npy (S,); optionally actions.npy (S, A), frame_times.npy (F,) and state_times.npy (S,) in \
seconds (without them both run at --fps, one state per frame)"""


def read_folder(folder: str | Path, fps: float) -> RecordedDemo:
    folder = Path(folder)

    def need(name: str) -> Path:
        path = folder / name
        if not path.exists():
            raise RoboFlow4DError(f"{folder}: {name} is missing; {FOLDER_LAYOUT}")
        return path

    instruction = need("instruction.txt").read_text().strip()
    intrinsic, extrinsic = read_calibration(need("calibration.json"))
    rgb = _read_frames(folder)
    depth = _read_depth(folder / "depth", len(rgb)) if (folder / "depth").is_dir() else None
    joints = np.load(folder / "joints.npy") if (folder / "joints.npy").is_file() else None
    mask = None
    if (folder / "mask.png").is_file():
        from PIL import Image

        mask = np.asarray(Image.open(folder / "mask.png").convert("L")) > 127
    if joints is None and mask is None:
        raise RoboFlow4DError(f"{folder}: neither joints.npy (tracks by forward kinematics) nor mask.png (tracks "
                              f"from the video); {FOLDER_LAYOUT}")
    gripper = np.load(need("gripper.npy")).reshape(-1)
    actions = np.load(folder / "actions.npy") if (folder / "actions.npy").is_file() else None
    frame_times = _times(folder / "frame_times.npy", len(rgb), fps)
    states = len(gripper) if joints is None else len(joints)
    state_times = _times(folder / "state_times.npy", states, fps)
    if not (folder / "frame_times.npy").is_file() and not (folder / "state_times.npy").is_file() \
            and len(rgb) != states:
        raise RoboFlow4DError(f"{folder}: {len(rgb)} frames and {states} joint states, and no frame_times.npy / "
                              "state_times.npy to align them by: give the timestamps, or one state per frame")
    return RecordedDemo(folder.name, instruction, rgb, frame_times, intrinsic, extrinsic, joints, state_times,
                        gripper, depth, actions, mask=mask)


def _times(path: Path, count: int, fps: float) -> np.ndarray:
    return np.load(path).astype(np.float64).reshape(-1) if path.is_file() else np.arange(count) / fps


def _read_frames(folder: Path) -> np.ndarray:
    from PIL import Image

    if (folder / "rgb.mp4").is_file():
        from roboflow4d.data.lerobot import decode_span

        return decode_span(folder / "rgb.mp4", 0.0, float("inf"), 1000.0)
    files = sorted((folder / "rgb").glob("*.png")) + sorted((folder / "rgb").glob("*.jpg"))
    if not files:
        raise RoboFlow4DError(f"{folder}: no rgb/*.png, rgb/*.jpg or rgb.mp4; {FOLDER_LAYOUT}")
    return np.stack([np.asarray(Image.open(f).convert("RGB")) for f in files])


def _read_depth(folder: Path, count: int) -> np.ndarray:
    from PIL import Image

    files = sorted(folder.glob("*.npy")) or sorted(folder.glob("*.png"))
    if len(files) != count:
        raise RoboFlow4DError(f"{folder}: {len(files)} depth images for {count} frames")
    if files[0].suffix == ".npy":
        return np.stack([np.load(f).astype(np.float32) for f in files])
    return np.stack([np.asarray(Image.open(f), dtype=np.float32) * 1e-3 for f in files])  # uint16 millimetres


def recording_folders(path: str | Path) -> list[Path]:
    """``path`` itself if it is a recording (it has instruction.txt), else the recordings inside it."""
    path = Path(path)
    if not path.is_dir():
        raise RoboFlow4DError(f"{path} is not a folder: give a recording folder or a folder of them")
    if (path / "instruction.txt").is_file():
        return [path]
    found = sorted(p for p in path.iterdir() if (p / "instruction.txt").is_file())
    if not found:
        raise RoboFlow4DError(f"{path} holds no recording (a folder with instruction.txt); {FOLDER_LAYOUT}")
    return found


def import_recordings(recordings, count: int, out: str | Path, robot: RobotModel | None, settings: ImportSettings, *,
                      progress: bool = True) -> list[Path]:
    """One episode file per recording (an iterable of :class:`RecordedDemo`, read one at a time)."""
    episodes = (episode_from_recording(demo, robot, settings, seed=i) for i, demo in enumerate(recordings))
    return write_episodes(episodes, count, out, progress=progress)


def write_episodes(episodes, count: int, out: str | Path, *, progress: bool = True) -> list[Path]:
    """Episodes (an iterable, made one at a time) into a new folder that takes the name ``out`` only once
    every one is in: a bad recording leaves nothing behind."""
    from tqdm import tqdm

    from roboflow4d.data.episodes import episode_path, write_episode
    from roboflow4d.fileio import new_folder

    with new_folder(out) as partial:
        for i, episode in enumerate(tqdm(episodes, total=count, desc="import", disable=not progress)):
            write_episode(episode_path(partial, i), episode)
    return sorted(Path(out).glob("episode_*.h5"))


def import_folders(folders: list[Path], out: str | Path, robot: RobotModel | None, settings: ImportSettings, *,
                   fps: float = 20.0, progress: bool = True) -> list[Path]:
    """``roboflow4d import --format folder``."""
    return import_recordings((read_folder(f, fps) for f in folders), len(folders), out, robot, settings,
                             progress=progress)


def read_calibration(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(intrinsic 3x3, extrinsic 3x4 base -> camera) from a calibration JSON file."""
    try:
        calibration = json.loads(Path(path).read_text())
        return (np.asarray(calibration["intrinsic"], np.float64),
                np.asarray(calibration["extrinsic"], np.float64)[:3])
    except (OSError, ValueError, KeyError) as err:
        raise RoboFlow4DError(f"{path} needs 'intrinsic' (3x3) and 'extrinsic' (robot base -> camera) ({err})") from err
