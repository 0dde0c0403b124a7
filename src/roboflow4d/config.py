"""Typed, validated configurations for the data pipeline.

Every artifact stores the configuration that made it (as JSON), so that it can be rebuilt or compared.
Values are validated on construction: a bad value raises :class:`RoboFlow4DError` naming the option.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from roboflow4d.errors import RoboFlow4DError

T = TypeVar("T")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise RoboFlow4DError(message)


def config_from_dict(cls: type[T], data: dict[str, Any], migrations: dict | None = None) -> T:
    """Rebuild a (possibly nested) config dataclass from :func:`dataclasses.asdict` output. A config with a
    ``config_version`` field is first brought to the current version by ``migrations`` (version -> a function
    of the dict; a dict without the key is version 1). An option the class does not know is refused."""
    data = dict(data)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    if "config_version" in fields:
        data = _migrated(cls, data, fields["config_version"].default, migrations or {})
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise RoboFlow4DError(f"{cls.__name__}: unknown option(s) {', '.join(unknown)}; known: {', '.join(fields)}")
    kwargs = {}
    hints = typing.get_type_hints(cls)
    for name, value in data.items():
        sub = _dataclass_of(hints[name])
        if sub is not None and isinstance(value, dict):
            value = config_from_dict(sub, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def _migrated(cls: type, data: dict, current: int, migrations: dict) -> dict:
    version = data.get("config_version", 1)
    if not isinstance(version, int) or version > current:
        raise RoboFlow4DError(f"{cls.__name__} config_version {version!r} is newer than this roboflow4d's "
                              f"({current}): upgrade roboflow4d")
    while version < current:
        if version not in migrations:
            raise RoboFlow4DError(f"{cls.__name__} config_version {version} cannot be read by this roboflow4d")
        data = migrations[version](data)
        version += 1
    data["config_version"] = current
    return data


def _dataclass_of(hint) -> type | None:
    """The dataclass a field's type names, alone or as ``X | None``; else None."""
    if dataclasses.is_dataclass(hint):
        return hint
    subs = [a for a in typing.get_args(hint) if dataclasses.is_dataclass(a)]
    return subs[0] if len(subs) == 1 else None


def override(config: T, assignments: list[str]) -> T:
    """``config`` with ``key=value`` assignments applied (``a.b=v`` reaches nested configs); each value is
    parsed as JSON when it can be (numbers, booleans, null, lists), else taken as a string."""
    data = dataclasses.asdict(config)
    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        if not sep:
            raise RoboFlow4DError(f"--set expects key=value, got {assignment!r}")
        *parents, leaf = key.split(".")
        target = data
        for part in parents:
            if part in target and target[part] is None:
                raise RoboFlow4DError(f"--set {key}: {part!r} is off (null): turn it on first with --set {part}={{}}")
            if not isinstance(target.get(part), dict):
                raise RoboFlow4DError(f"--set {key}: {part!r} is not a group of options")
            target = target[part]
        if leaf not in target:
            raise RoboFlow4DError(f"--set {key}: no such option; options here: {', '.join(sorted(target))}")
        try:
            target[leaf] = json.loads(text)
        except json.JSONDecodeError:
            target[leaf] = text
        if isinstance(target[leaf], dict):  # a group turned on (e.g. goal={}): its options, with their defaults
            data = dataclasses.asdict(config_from_dict(type(config), data))
    return config_from_dict(type(config), data)


def config_to_json(config: Any) -> str:
    return json.dumps(dataclasses.asdict(config), sort_keys=True)


@dataclass(frozen=True)
class CollectConfig:
    """How demonstrations are made (``roboflow4d collect``)."""

    env_id: str = "PushCube-v1"
    num_demos: int = 10
    seed: int = 0
    max_attempts: int = 0  # seeds tried at most; 0 means 2 * num_demos + 10
    resolution: int = 128  # base camera width = height, pixels
    sim_backend: str = "auto"  # "auto" (GPU when present), "cpu" or "gpu"
    control_mode: str = "pd_joint_pos"  # what the motion planner commands
    robot: str = "auto"  # "auto": the Panda without wrist camera wherever the task allows it
    mesh_points_per_link: int = 256  # link-frame surface samples stored per gripper link
    show_goal: bool = True  # render goal markers that the task hides from cameras (PickCube's goal sphere)
    wrist: bool = False  # LIBERO: frames also hold the eye-in-hand camera's view (obs/wrist_rgb)

    def __post_init__(self) -> None:
        _require(self.num_demos >= 1, f"--num-demos must be at least 1, got {self.num_demos}")
        _require(self.seed >= 0, f"--seed must be >= 0, got {self.seed}")
        _require(self.max_attempts >= 0, f"--max-attempts must be >= 0, got {self.max_attempts}")
        _require(16 <= self.resolution <= 1024, f"--resolution must be in [16, 1024], got {self.resolution}")
        _require(self.sim_backend in ("auto", "cpu", "gpu"), "--sim-backend must be auto, cpu or gpu")
        _require(self.mesh_points_per_link >= 8, "mesh_points_per_link must be at least 8")

    @property
    def attempts(self) -> int:
        return self.max_attempts or 2 * self.num_demos + 10


@dataclass(frozen=True)
class TrackConfig:
    """How query points on the gripper are chosen and when a tracked point counts as visible."""

    method: Literal["mask", "mesh"] = "mask"  # "mask": the paper's way (first-frame segmentation + depth)
    num_candidates: int = 400  # points sampled before filtering; N are kept after it
    depth_tolerance: float = 0.01  # metres: a point is visible if it is this close to the depth surface
    min_mask_pixels: int = 20  # fewer gripper pixels in the first frame -> mesh fallback
    # "start": each sample chooses its own points in its start frame, as the planner does at run time (the
    # gripper pixels the camera sees now); "first": one set of points per episode, chosen in its first frame
    # and followed through all its samples (a point may be hidden at a later sample's start)
    query_frame: Literal["first", "start"] = "start"
    seed: int = 0

    def __post_init__(self) -> None:
        _require(self.method in ("mask", "mesh"), f"track method must be 'mask' or 'mesh', got {self.method!r}")
        _require(self.query_frame in ("first", "start"),
                 f"--query-frame must be 'first' or 'start', got {self.query_frame!r}")
        _require(self.num_candidates >= 1, "num_candidates must be >= 1")
        _require(self.depth_tolerance > 0, "depth_tolerance must be > 0")


@dataclass(frozen=True)
class FilterConfig:
    """The three-stage track filter (paper, appendix "Data Generation"); distances in metres."""

    static_max_motion: float = 0.005  # a track that never moves farther than this from its start is static
    outlier_mad_k: float = 6.0  # a point this many MADs from the median point (at frame 0) is an outlier
    outlier_min_distance: float = 0.15  # ...and at least this far from it
    max_step: float = 0.05  # a track that moves more than this between two frames has jumped

    def __post_init__(self) -> None:
        for name in ("static_max_motion", "outlier_mad_k", "outlier_min_distance", "max_step"):
            _require(getattr(self, name) > 0, f"filter {name} must be > 0")


@dataclass(frozen=True)
class SegmentConfig:
    """Atomic-task segmentation from the binarised gripper signal."""

    debounce: int = 3  # a gripper change counts only if the new state holds this many frames
    min_length: int = 10  # l_min: shorter segments are dropped

    def __post_init__(self) -> None:
        _require(self.debounce >= 1, f"--debounce must be >= 1, got {self.debounce}")
        _require(self.min_length >= 2, f"--l-min must be >= 2, got {self.min_length}")


@dataclass(frozen=True)
class FlowConfig:
    """How flow samples are cut from tracked episodes (``roboflow4d make-flows``)."""

    num_points: int = 32  # N
    num_keyframes: int = 10  # K
    gamma: float = 1.5  # keyframe warp exponent; > 1 puts more keyframes near the goal
    keyframe_warp: Literal["goal", "paper"] = "goal"  # see roboflow4d.data.segments.keyframe_warp
    history: int = 2  # n image frames ending at the start frame
    # the oldest of the n frames is the episode's first (what the planner saw when the episode began, before
    # the arm or a carried object hid anything), the other n - 1 end at the start frame
    first_frame: bool = False
    stride: int = 2  # start frames are taken every `stride` frames inside a segment
    val_fraction: float = 0.1  # episodes held out for validation
    split_seed: int = 0
    teacher_grid: int = 4  # the geometric teacher pools the point map on a grid x grid layout
    tracks: TrackConfig = field(default_factory=TrackConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    segments: SegmentConfig = field(default_factory=SegmentConfig)

    def __post_init__(self) -> None:
        _require(self.num_points >= 1, f"--num-points must be >= 1, got {self.num_points}")
        _require(self.num_keyframes >= 2, f"--num-keyframes must be >= 2, got {self.num_keyframes}")
        _require(self.gamma > 0, f"--gamma must be > 0, got {self.gamma}")
        _require(self.keyframe_warp in ("goal", "paper"), "--keyframe-warp must be 'goal' or 'paper'")
        _require(self.history >= 1, f"--history must be >= 1, got {self.history}")
        _require(self.history >= 2 or not self.first_frame, "--first-frame needs --history >= 2")
        _require(self.stride >= 1, f"--stride must be >= 1, got {self.stride}")
        _require(0.0 <= self.val_fraction < 1.0, f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        _require(self.teacher_grid >= 1, "teacher_grid must be >= 1")
        _require(
            self.tracks.num_candidates >= self.num_points,
            f"num_candidates ({self.tracks.num_candidates}) must be >= --num-points ({self.num_points})",
        )

