"""``roboflow4d goal-views``: an episode's first frame rendered again with its goal marker elsewhere.

A goal reader (model/goal/reader.py) learns where a task's goal is from the frames it reads. On PickCube the
carry's goal is the green goal sphere, and a flow file of 300 demos shows only 300 of them: one per
episode, each seen from one camera, where the sphere's height above the table shows only in its apparent
size (a few pixels). A goal view is the episode's first frame (the frame a goal reader reads, the oldest of its
history, with ``make-flows --first-frame``) rendered again by the simulator with the marker moved to
a position drawn from the task's own prior: the env is reset with another seed and its marker's position
taken, then reset with the episode's seed (which gives the episode's first frame, checked against the flow
file) and the marker moved there. The cube, the robot, the lighting and the camera stay the episode's.
With ``--frame carry`` the views are of frames of the episode's last atomic task instead (the start frames
a start frame's glimpse head reads, ``goal.reader.start_head``), reached by replaying the demo's actions
from that reset, each checked against the flow file too; the marker is moved only in the rendering env,
never in the one that steps, so the replay stays the episode's.

The views file (attribute ``kind`` "goal_views") holds, per training episode of the flow file (by its
index there): ``rgb`` (V, H, W, 3) uint8, ``marker`` (V, 3) the marker's centre in each view (metres, world
frame), ``frame_t`` (V,) the frame each view is of, and the attribute ``marker``, its centre in the
episode itself. The training loop (``train-flow --goal-views``, and ``--start-views`` for carry frames)
gives each sample one of its episode's views; a sample whose atomic task ends at the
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
from roboflow4d.data.dataset import FlowDataset
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.flow_file import open_flow_file, open_versioned
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path, output_file

GOAL_VIEWS_SCHEMA_VERSION = 1
KIND = "goal_views"  # the file's "kind" attribute: a flow file has the same schema version
# A reset render may differ from the recorded first frame by rounding; a different scene differs by much more.
MAX_CHANGED_SHARE = 0.01  # of the pixels, each by more than CHANGED_LEVEL
CHANGED_LEVEL = 16
FRAMES = ("first", "carry")


@dataclass(frozen=True)
class GoalViewsConfig:
    views: int = 24  # per training episode
    seed: int = 0  # of the marker positions' draws
    # which frames are rendered: "first", the episode's first frame (what a reader of the oldest frame
    # reads); "carry", frames of the episode's last atomic task, each view at the start frame of one of the
    # flow file's samples of it, reached by replaying the demo's actions (what the start frame's glimpse
    # head, goal.reader.start_head, reads; train-flow --start-views)
    frame: str = "first"

    def __post_init__(self) -> None:
        if self.views < 1:
            raise RoboFlow4DError(f"--views must be at least 1, got {self.views}")
        if self.frame not in FRAMES:
            raise RoboFlow4DError(f"--frame must be one of {', '.join(FRAMES)}, got {self.frame!r}")
        if self.seed < 0:
            raise RoboFlow4DError(f"--seed must be >= 0, got {self.seed}")


@dataclass
class GoalViewsReport:
    episodes: int = 0
    views: int = 0
    recorded_max_diff: int = 0  # the largest pixel difference between a render and its recorded frame
    seconds: float = 0.0
    file_mb: float = 0.0

    def summary(self) -> str:
        return (f"{self.views} goal views of {self.episodes} episodes ({self.views // max(self.episodes, 1)} "
                f"each); renders within {self.recorded_max_diff} levels of the recorded frames; "
                f"{self.seconds:.0f} s, {self.file_mb:.0f} MB")


def draw_seeds(config: GoalViewsConfig, episode_seed: int) -> np.ndarray:
    """The reset seeds (V,) whose goal markers an episode's views show: fixed by the config's seed and the
    episode's, and kept away from the collection's seeds (which count up from small numbers)."""
    rng = np.random.default_rng([config.seed, episode_seed])
    return rng.integers(2**20, 2**31 - 1, size=config.views)


def _demo_files(demo_dirs: list[str | Path]) -> dict[str, Path]:
    """Demo episode files by the name a flow file gives them (folder/stem)."""
    return {f"{path.parent.name}/{path.stem}": path for d in demo_dirs for path in episode_files(d)}


def _check_frame(render: np.ndarray, recorded: np.ndarray, name: str, t: int = 0) -> int:
    """The largest level by which a render differs from the recorded frame ``t``; an error where it shows
    another scene."""
    diff = np.abs(render.astype(np.int16) - recorded.astype(np.int16))
    if render.shape != recorded.shape or (diff.max(-1) > CHANGED_LEVEL).mean() > MAX_CHANGED_SHARE:
        how = ("the simulator's reset with the episode's seed" if t == 0
               else "replaying the episode's actions from the reset with its seed")
        raise RoboFlow4DError(
            f"{name}: {how} does not render its recorded frame {t} (another scene): were these demos collected "
            "with other settings or another ManiSkill release? Collect them again, or make goal views only "
            "from demos this installation collected")
    return int(diff.max())


def carry_frames(episode: np.ndarray, segment: np.ndarray, start_t: np.ndarray, index: int) -> np.ndarray:
    """The sorted start frames of a flow file's samples (its ``episode``, ``segment`` and ``start_t``
    columns) of episode ``index``'s last atomic task."""
    mine = episode == index
    return np.unique(start_t[mine & (segment == segment[mine].max())])


def draw_frames(config: GoalViewsConfig, episode_seed: int, frames: np.ndarray) -> np.ndarray:
    """(V,) the frame each of an episode's views is rendered at, drawn from ``frames``: fixed by the
    config's seed and the episode's."""
    return np.random.default_rng([config.seed, episode_seed, 1]).choice(frames, size=config.views)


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

    def render(self, episode_seed: int, actions: np.ndarray, frame_t: np.ndarray, markers: np.ndarray
               ) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray]:
        """The episode reset with its seed and replayed by its ``actions`` (T, A) as far as the latest of the
        times ``frame_t`` (V,; all 0: the first frame alone, no step): its frames at those times by time,
        the marker's own position (3,), and view v, frame ``frame_t[v]`` with the marker at ``markers[v]``
        (V, H, W, 3). The steps run in the env that does not render, whose state the rendering env takes at
        each of those times; the marker is moved in the rendering env alone and put back, so the replay is
        the episode's."""
        import torch
        from mani_skill.utils.structs.pose import Pose

        env = self.render_env
        # a freshly built scene, as collect replays each episode (roboflow4d.envs.maniskill.replay)
        obs = self._ms.reset_in_fresh_scene(env, episode_seed)
        own = self.marker_position(env)
        marker = self._marker(env)
        frames, views = {}, [None] * len(frame_t)

        def capture(t: int, obs) -> None:
            frames[t] = self._ms.observe(env, obs)["rgb"]
            for v in np.flatnonzero(frame_t == t):
                marker.set_pose(Pose.create_from_pq(torch.as_tensor(markers[v], dtype=torch.float32)[None]))
                views[v] = self._ms.observe(env, env.unwrapped.get_obs())["rgb"]
            marker.set_pose(Pose.create_from_pq(torch.as_tensor(own, dtype=torch.float32)[None]))

        if 0 in frame_t:
            capture(0, obs)
        if frame_t.max() > 0:  # stepped without rendering, and the render env set to each frame's state
            physics = self.draw_env
            self._ms.reset_in_fresh_scene(physics, episode_seed)
            for t, action in enumerate(actions[:int(frame_t.max())], start=1):
                physics.step(action[None])
                if t in frame_t:
                    env.unwrapped.set_state_dict(physics.unwrapped.get_state_dict())
                    capture(t, env.unwrapped.get_obs())
        return frames, own, np.stack(views)

    def close(self) -> None:
        self.draw_env.close()
        self.render_env.close()


def make_goal_views(flows: str | Path, demo_dirs: list[str | Path], out: str | Path, config: GoalViewsConfig,
                    *, progress: bool = True, limit: int | None = None) -> GoalViewsReport:
    """Render ``config.views`` goal views of each training episode of ``flows`` (its demos in
    ``demo_dirs``) into ``out``; ``limit`` renders only the first that many episodes (for tests)."""
    start = time.perf_counter()
    flows, out = Path(flows), output_file(out)
    with open_flow_file(flows) as f:
        flow_config = json.loads(f.attrs.get("config", "{}"))
        episodes = [(index, dict(group.attrs)) for index, group in
                    sorted(((int(k), g) for k, g in f["episodes"].items()))]
        columns = f["episode"][()], f["segment"][()], f["start_t"][()]
    if config.frame == "first" and not flow_config.get("first_frame", False):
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
                recorded = source[f"episodes/{index}/rgb"]
                frame_t = (np.zeros(config.views, dtype=np.int64) if config.frame == "first"
                           else draw_frames(config, episode.seed, carry_frames(*columns, index)))
                renders, own, views = scene.render(episode.seed, episode.actions, frame_t, markers)
                for t, render in renders.items():
                    report.recorded_max_diff = max(report.recorded_max_diff,
                                                   _check_frame(render, recorded[t], name, t))
                group = f.create_group(f"episodes/{index}")
                group.create_dataset("rgb", data=views, compression="gzip", compression_opts=4,
                                     chunks=(1, *views.shape[1:]))
                group["marker"] = markers
                group["frame_t"] = frame_t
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


def open_goal_views(path: str | Path, frame: str | None = None) -> h5py.File:
    """Open and check a goal views file, of ``frame``'s renders if given (:attr:`GoalViewsConfig.frame`);
    errors name the file and how to remake it."""
    fix = f"make it with `roboflow4d goal-views --frame {frame or 'first'} --out {path}`"
    f = open_versioned(path, "goal views", GOAL_VIEWS_SCHEMA_VERSION, fix)
    if f.attrs.get("kind") != KIND:
        f.close()
        raise RoboFlow4DError(f"{path} is not a goal views file (another kind of HDF5 file, a flow file say); {fix}")
    rendered = json.loads(f.attrs.get("config", "{}")).get("frame", "first")
    if frame is not None and rendered != frame:
        f.close()
        raise RoboFlow4DError(f"{path} holds views of the {rendered!r} frames, not of the {frame!r} ones; {fix}")
    return f


class GoalViewDataset(FlowDataset):
    """A split's flow samples (:class:`~roboflow4d.data.dataset.FlowDataset`), each with one goal view of its
    episode (see the module's docstring):

    - ``view_image``: (3, H, W) float32 in [0, 1], the episode's first frame with the marker elsewhere;
    - ``view_marker``, ``marker``: (3,) float32, the marker's centre in the view and in the episode;
    - ``goal_follows_marker``: a bool scalar, whether the sample's atomic task is its episode's last;
    - with ``start_views`` (a file of ``goal-views --frame carry``), ``start_view_image`` and
      ``start_view_marker``: one of the episode's carry frames with the marker elsewhere, and where.

    Which view an item gets is drawn from (the epoch, the item), so a resumed run sees the same views; the
    training loop sets the epoch (:meth:`set_epoch`)."""

    def __init__(self, path: str | Path, views: str | Path, split: str = "train",
                 start_views: str | Path | None = None):
        super().__init__(path, split)
        if not self.first_frame:
            raise RoboFlow4DError(f"{path} was made without --first-frame: goal views replace each sample's "
                                  "oldest frame, the episode's first, which only such a file's samples hold")
        with open_flow_file(path) as f:
            episode, segment = f["episode"][()], f["segment"][()]
        last = {e: segment[episode == e].max() for e in np.unique(episode[self.indices])}
        self._follows = np.array([segment[i] == last[episode[i]] for i in self.indices])
        names = {int(e): self.episode_names[int(e)] for e in last}
        self.views_path = Path(views)
        self._markers = _episode_markers(self.views_path, names, path, split, "first")
        self.start_views_path = None if start_views is None else Path(start_views)
        self._start_markers = (None if start_views is None
                               else _episode_markers(self.start_views_path, names, path, split, "carry"))
        self.epoch = 0
        self._files: dict[Path, h5py.File] = {}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _view(self, path: Path, episode: int, markers: np.ndarray, item: int, *stream: int
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """One view of ``episode`` in ``path``, drawn by (the epoch, the item, ``stream``): its image and
        its marker."""
        view = int(np.random.default_rng([self.epoch, int(self.indices[item]), *stream]).integers(len(markers)))
        if path not in self._files:
            self._files[path] = h5py.File(path, "r")
        rgb = self._files[path][f"episodes/{episode}/rgb"][view]
        return (torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0),
                torch.from_numpy(markers[view].astype(np.float32)))

    def __getitem__(self, item: int) -> dict:
        sample = super().__getitem__(item)
        episode = int(sample["episode"])
        markers, own = self._markers[episode]
        sample["view_image"], sample["view_marker"] = self._view(self.views_path, episode, markers, item)
        sample["marker"] = torch.from_numpy(own)
        sample["goal_follows_marker"] = torch.tensor(bool(self._follows[item]))
        if self._start_markers is not None:
            sample["start_view_image"], sample["start_view_marker"] = self._view(
                self.start_views_path, episode, self._start_markers[episode][0], item, 1)
        return sample

    def __getstate__(self):
        state = super().__getstate__()
        state["_files"] = {}
        return state


def _episode_markers(views: Path, names: dict[int, str], flows: str | Path, split: str, frame: str
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per episode of ``names`` (index -> name), the markers of its views in the goal views file ``views``
    (of ``frame``'s renders) and its own marker; an error where the file does not fit the flow file."""
    with open_goal_views(views, frame) as f:
        groups = f["episodes"]
        missing = [name for e, name in names.items() if str(e) not in groups]
        wrong = [name for e, name in names.items() if str(e) in groups and groups[str(e)].attrs["name"] != name]
        if missing or wrong:
            bad = (missing or wrong)[0]
            raise RoboFlow4DError(
                f"{views} does not fit {flows}: {len(missing)} of its {split} episodes have no views and "
                f"{len(wrong)} have another episode's (first: {bad}); make the views of this flow file with "
                f"`roboflow4d goal-views --flows {flows} --frame {frame}`")
        return {e: (groups[str(e)]["marker"][()], groups[str(e)].attrs["marker"].astype(np.float32)) for e in names}
