"""``roboflow4d goal-views``: an episode's first frame rendered again with its goal marker elsewhere.

A goal reader (model/goal_reader.py) learns where a task's goal is from the frames it reads. On PickCube the
carry's goal is the green goal sphere, and a flow file of 300 demos shows only 300 of them: one per
episode, each seen from one camera, where the sphere's height above the table shows only in its apparent
size (a few pixels). A goal view is the episode's first frame (the frame a reader of ``goal_reader_frame=
oldest`` reads, with ``make-flows --first-frame``) rendered again by the simulator with the marker moved to
a position drawn from the task's own prior: the env is reset with another seed and its marker's position
taken, then reset with the episode's seed (which gives the episode's first frame, checked against the flow
file) and the marker moved there. The cube, the robot, the lighting and the camera stay the episode's.

The views file (attribute ``kind`` "goal_views") holds, per training episode of the flow file (by its
index there): ``rgb`` (V, H, W, 3) uint8, ``marker`` (V, 3) the marker's centre in each view (metres, world
frame), and the attribute ``marker``, its centre in the episode itself. The training loop (``train-flow
--goal-views``) gives each sample one of its episode's views; a sample whose atomic task ends at the
marker (the episode's last task, which the task's success condition puts there) has its goal moved with
the marker, any other keeps its goal. Written atomically: a run that stops leaves no file.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from roboflow4d.config import CollectConfig
from roboflow4d.data.collect import episode_files
from roboflow4d.data.dataset import FlowDataset, open_flow_file, open_versioned
from roboflow4d.data.episodes import read_episode
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path

GOAL_VIEWS_SCHEMA_VERSION = 1
KIND = "goal_views"  # the file's "kind" attribute: a flow file has the same schema version
# A reset render may differ from the recorded first frame by rounding; a different scene differs by much more.
MAX_CHANGED_SHARE = 0.01  # of the pixels, each by more than CHANGED_LEVEL
CHANGED_LEVEL = 16


@dataclass(frozen=True)
class GoalViewsConfig:
    views: int = 24  # per training episode
    seed: int = 0  # of the marker positions' draws

    def __post_init__(self) -> None:
        if self.views < 1:
            raise RoboFlow4DError(f"--views must be at least 1, got {self.views}")
        if self.seed < 0:
            raise RoboFlow4DError(f"--seed must be >= 0, got {self.seed}")


@dataclass
class GoalViewsReport:
    episodes: int = 0
    views: int = 0
    first_frame_max_diff: int = 0  # the largest pixel difference between a reset render and its first frame
    seconds: float = 0.0
    file_mb: float = 0.0

    def summary(self) -> str:
        return (f"{self.views} goal views of {self.episodes} episodes ({self.views // max(self.episodes, 1)} "
                f"each); reset renders within {self.first_frame_max_diff} levels of the recorded first frames; "
                f"{self.seconds:.0f} s, {self.file_mb:.0f} MB")


def draw_seeds(config: GoalViewsConfig, episode_seed: int) -> np.ndarray:
    """The reset seeds (V,) whose goal markers an episode's views show: fixed by the config's seed and the
    episode's, and kept away from the collection's seeds (which count up from small numbers)."""
    rng = np.random.default_rng([config.seed, episode_seed])
    return rng.integers(2**20, 2**31 - 1, size=config.views)


def _demo_files(demo_dirs: list[str | Path]) -> dict[str, Path]:
    """Demo episode files by the name a flow file gives them (folder/stem)."""
    return {f"{path.parent.name}/{path.stem}": path for d in demo_dirs for path in episode_files(d)}


def _check_first_frame(render: np.ndarray, recorded: np.ndarray, name: str) -> int:
    diff = np.abs(render.astype(np.int16) - recorded.astype(np.int16))
    if render.shape != recorded.shape or (diff.max(-1) > CHANGED_LEVEL).mean() > MAX_CHANGED_SHARE:
        raise RoboFlow4DError(
            f"{name}: the simulator's reset with the episode's seed does not render its recorded first frame "
            "(another scene): were these demos collected with other settings or another ManiSkill release? "
            "Collect them again, or make goal views only from demos this installation collected")
    return int(diff.max())


class _MarkerScene:
    """One task's envs: one to draw marker positions from the task's prior, one to render."""

    def __init__(self, settings: CollectConfig):
        from roboflow4d.envs import maniskill

        self._ms = maniskill
        self.draw_env = maniskill.make_env(settings.env_id, render=False, control_mode=settings.control_mode,
                                           robot=settings.robot)
        self.render_env = maniskill.make_env(settings.env_id, render=True, resolution=settings.resolution,
                                             control_mode=settings.control_mode, robot=settings.robot)
        self.marker_name = self._marker(self.render_env).name

    @staticmethod
    def _marker(env):
        from roboflow4d.envs.maniskill import GOAL_MARKERS

        for name in GOAL_MARKERS:
            marker = getattr(env.unwrapped, name, None)
            if marker is not None:
                return marker
        raise RoboFlow4DError(f"{env.unwrapped.spec.id if env.unwrapped.spec else 'this task'} has no goal "
                              f"marker ({', '.join(GOAL_MARKERS)}) to move: goal views are for tasks whose goal "
                              "is a marker, such as PickCube-v1")

    def marker_position(self, env) -> np.ndarray:
        return np.asarray(self._marker(env).pose.p, dtype=np.float32).reshape(3)

    def draw(self, seeds: np.ndarray) -> np.ndarray:
        """(V, 3) the marker's positions after resets with these seeds: draws from the task's prior."""
        out = []
        for seed in seeds:
            self.draw_env.reset(seed=int(seed))
            out.append(self.marker_position(self.draw_env))
        return np.stack(out)

    def render(self, episode_seed: int, markers: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The episode's first frame (H, W, 3), the marker's own position (3,), and the frame with the marker
        at each of ``markers`` (V, H, W, 3)."""
        import torch
        from mani_skill.utils.structs.pose import Pose

        env = self.render_env
        obs, _ = env.reset(seed=episode_seed)
        first = self._ms.observe(env, obs)["rgb"]
        own = self.marker_position(env)
        marker = self._marker(env)
        views = []
        for p in markers:
            marker.set_pose(Pose.create_from_pq(torch.as_tensor(p, dtype=torch.float32)[None]))
            views.append(self._ms.observe(env, env.unwrapped.get_obs())["rgb"])
        marker.set_pose(Pose.create_from_pq(torch.as_tensor(own, dtype=torch.float32)[None]))
        return first, own, np.stack(views)

    def close(self) -> None:
        self.draw_env.close()
        self.render_env.close()


def make_goal_views(flows: str | Path, demo_dirs: list[str | Path], out: str | Path, config: GoalViewsConfig,
                    *, progress: bool = True, limit: int | None = None) -> GoalViewsReport:
    """Render ``config.views`` goal views of each training episode of ``flows`` (its demos in
    ``demo_dirs``) into ``out``; ``limit`` renders only the first that many episodes (for tests)."""
    start = time.perf_counter()
    flows, out = Path(flows), Path(out)
    with open_flow_file(flows) as f:
        flow_config = json.loads(f.attrs.get("config", "{}"))
        episodes = [(index, dict(group.attrs)) for index, group in
                    sorted(((int(k), g) for k, g in f["episodes"].items()))]
    if not flow_config.get("first_frame", False):
        raise RoboFlow4DError(f"{flows} was made without --first-frame: goal views are renders of each episode's "
                              "first frame, which only such a file's samples hold (remake it with make-flows "
                              "--first-frame)")
    train = [(i, attrs) for i, attrs in episodes if attrs["split"] == "train"][:limit]
    demos = _demo_files(demo_dirs)
    missing = [str(attrs["name"]) for _, attrs in train if str(attrs["name"]) not in demos]
    if missing:
        raise RoboFlow4DError(f"{len(missing)} of {flows}'s training episodes are in none of the demo folders "
                              f"given (first: {missing[0]}): pass the folders make-flows read (--demos)")
    report = GoalViewsReport()
    scenes: dict[str, _MarkerScene] = {}
    try:
        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f, open_flow_file(flows) as source:
            f.attrs.update(schema_version=GOAL_VIEWS_SCHEMA_VERSION, kind=KIND,
                           config=json.dumps(dataclasses.asdict(config)), flows=flows.name)
            for index, attrs in tqdm(train, desc="goal-views", unit="episode", disable=not progress):
                name = str(attrs["name"])
                episode = read_episode(demos[name], images=False)
                settings = CollectConfig(**{k: v for k, v in json.loads(episode.config_json).items()
                                            if k in {fl.name for fl in dataclasses.fields(CollectConfig)}})
                if not settings.show_goal:
                    raise RoboFlow4DError(f"{name} was collected with --hide-goal: its frames show no marker to "
                                          "move")
                key = json.dumps([settings.env_id, settings.resolution, settings.control_mode, settings.robot])
                if key not in scenes:
                    scenes[key] = _MarkerScene(settings)
                scene = scenes[key]
                markers = scene.draw(draw_seeds(config, episode.seed))
                first, own, views = scene.render(episode.seed, markers)
                report.first_frame_max_diff = max(report.first_frame_max_diff,
                                                  _check_first_frame(first, source[f"episodes/{index}/rgb"][0],
                                                                     name))
                group = f.create_group(f"episodes/{index}")
                group.create_dataset("rgb", data=views, compression="gzip", compression_opts=4,
                                     chunks=(1, *views.shape[1:]))
                group["marker"] = markers
                group.attrs.update(name=name, seed=episode.seed, marker=own, env_id=settings.env_id,
                                   marker_name=scene.marker_name)
                report.episodes += 1
                report.views += len(views)
    finally:
        for scene in scenes.values():
            scene.close()
    report.seconds = time.perf_counter() - start
    report.file_mb = out.stat().st_size / 2**20
    return report


def open_goal_views(path: str | Path) -> h5py.File:
    """Open and check a goal views file; errors name the file and how to remake it."""
    fix = f"make it with `roboflow4d goal-views --out {path}`"
    f = open_versioned(path, "goal views", GOAL_VIEWS_SCHEMA_VERSION, fix)
    if f.attrs.get("kind") != KIND:
        f.close()
        raise RoboFlow4DError(f"{path} is not a goal views file (another kind of HDF5 file, a flow file say); {fix}")
    return f


class GoalViewDataset(FlowDataset):
    """A split's flow samples (:class:`~roboflow4d.data.dataset.FlowDataset`), each with one goal view of its
    episode (see the module's docstring):

    - ``view_image``: (3, H, W) float32 in [0, 1], the episode's first frame with the marker elsewhere;
    - ``view_marker``, ``marker``: (3,) float32, the marker's centre in the view and in the episode;
    - ``goal_follows_marker``: a bool scalar, whether the sample's atomic task is its episode's last.

    Which view an item gets is drawn from (the epoch, the item), so a resumed run sees the same views; the
    training loop sets the epoch (:meth:`set_epoch`)."""

    def __init__(self, path: str | Path, views: str | Path, split: str = "train"):
        super().__init__(path, split)
        if not self.first_frame:
            raise RoboFlow4DError(f"{path} was made without --first-frame: goal views replace each sample's "
                                  "oldest frame, the episode's first, which only such a file's samples hold")
        self.views_path = Path(views)
        with open_flow_file(path) as f:
            episode, segment = f["episode"][()], f["segment"][()]
        last = {e: segment[episode == e].max() for e in np.unique(episode[self.indices])}
        self._follows = np.array([segment[i] == last[episode[i]] for i in self.indices])
        names = {int(e): self.episode_names[int(e)] for e in last}
        with open_goal_views(self.views_path) as f:
            groups = f["episodes"]
            missing = [name for e, name in names.items() if str(e) not in groups]
            wrong = [name for e, name in names.items() if str(e) in groups and groups[str(e)].attrs["name"] != name]
            if missing or wrong:
                bad = (missing or wrong)[0]
                raise RoboFlow4DError(
                    f"{self.views_path} does not fit {path}: {len(missing)} of its {split} episodes have no views "
                    f"and {len(wrong)} have another episode's (first: {bad}); make the views of this flow file "
                    f"with `roboflow4d goal-views --flows {path}`")
            self._markers = {e: (groups[str(e)]["marker"][()], groups[str(e)].attrs["marker"].astype(np.float32))
                             for e in names}
        self.epoch = 0
        self._views_file: h5py.File | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getitem__(self, item: int) -> dict:
        sample = super().__getitem__(item)
        episode = int(sample["episode"])
        markers, own = self._markers[episode]
        view = int(np.random.default_rng([self.epoch, int(self.indices[item])]).integers(len(markers)))
        if self._views_file is None:
            self._views_file = h5py.File(self.views_path, "r")
        rgb = self._views_file[f"episodes/{episode}/rgb"][view]
        sample["view_image"] = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
        sample["view_marker"] = torch.from_numpy(markers[view].astype(np.float32))
        sample["marker"] = torch.from_numpy(own)
        sample["goal_follows_marker"] = torch.tensor(bool(self._follows[item]))
        return sample

    def __getstate__(self):
        state = super().__getstate__()
        state["_views_file"] = None
        return state
