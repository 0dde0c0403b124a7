"""``roboflow4d make-flows``: tracked demonstrations -> goal-oriented flow samples in one HDF5 file (its schema:
:mod:`roboflow4d.data.flow_file`)."""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from roboflow4d.config import FlowConfig
from roboflow4d.data.episodes import episode_files, episode_task, image_size, read_episode
from roboflow4d.data.flow_file import FLOW_SCHEMA_VERSION, SPLITS, open_flow_file
from roboflow4d.data.segments import atomic_segments, gripper_signal, keyframe_times, start_frames
from roboflow4d.data.teacher import geometric_teacher, imported_teacher
from roboflow4d.data.tracks import gripper_tracks
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path, output_file

_STR = h5py.string_dtype()


@dataclass
class FlowReport:
    episodes: int = 0
    samples: int = 0
    train_samples: int = 0
    val_samples: int = 0
    test_samples: int = 0
    segments_per_episode: dict[int, int] = field(default_factory=dict)  # number of segments -> episodes
    track_sources: dict[str, int] = field(default_factory=dict)  # how the points were chosen -> count
    track_sources_per: str = "episode"  # what track_sources counts: "episode", or "sample" (query_frame "start")
    filter_removed: dict[str, int] = field(default_factory=dict)  # by the filter, from each first-frame choice
    seconds: float = 0.0
    file_mb: float = 0.0

    def summary(self) -> str:
        return (f"{self.episodes} episodes -> {self.samples} samples ({self.train_samples} train, "
                f"{self.val_samples} val, {self.test_samples} test); segments per episode {self.segments_per_episode}; "
                f"points per {self.track_sources_per} {self.track_sources}; filter removed {self.filter_removed}; "
                f"{self.file_mb:.1f} MB in {self.seconds:.0f} s")


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> np.ndarray:
    """Boolean (E,) mask of validation episodes: a seeded random choice of round(val_fraction * E)."""
    num_val = round(val_fraction * num_episodes)
    if val_fraction > 0 and num_episodes >= 2:
        num_val = max(num_val, 1)
    is_val = np.zeros(num_episodes, dtype=bool)
    is_val[np.random.default_rng(seed).permutation(num_episodes)[:num_val]] = True
    return is_val


def split_per_task(files: list[Path], val_fraction: float, seed: int) -> np.ndarray:
    """Boolean (E,) mask of validation episodes, chosen per task (:func:`split_episodes` over each task's files).

    In a multi-task file every task keeps training episodes; in a one-task file, however many folders its episodes
    come from, this is :func:`split_episodes` over all of them."""
    tasks = [episode_task(path) for path in files]
    is_val = np.zeros(len(files), dtype=bool)
    for task in dict.fromkeys(tasks):
        members = np.flatnonzero([t == task for t in tasks])
        is_val[members] = split_episodes(len(members), val_fraction, seed)
    return is_val


def held_out_episodes(flow_file: str | Path) -> dict[int, str]:
    """The validation episodes of an existing flow file, as seed -> instruction."""
    with open_flow_file(flow_file) as f:
        return {int(g.attrs["seed"]): str(g.attrs["instruction"]) for g in f["episodes"].values()
                if g.attrs["split"] == "val"}


def split_like(files: list[Path], flow_file: str | Path) -> np.ndarray:
    """Boolean (E,) mask holding out exactly the episodes (same seed, same task) held out in ``flow_file``.

    Growing a dataset this way keeps its validation episodes, so errors stay comparable across sizes."""
    wanted = held_out_episodes(flow_file)
    if not wanted:
        raise RoboFlow4DError(f"{flow_file} holds out no episode; give --val-fraction instead of --val-from")
    episodes = [read_episode(path, images=False) for path in files]
    theirs, ours = set(wanted.values()), {e.instruction for e in episodes}
    if not theirs <= ours:
        raise RoboFlow4DError(f"{flow_file} was made for another task ({sorted(theirs)[0]!r}; these demos: "
                              f"{sorted(ours)[0]!r}); give a flow file of the same task")
    is_val = np.array([wanted.get(e.seed) == e.instruction for e in episodes], dtype=bool)
    missing = sorted(set(wanted) - {e.seed for e in episodes})
    if missing:
        raise RoboFlow4DError(f"the demos lack {len(missing)} episode(s) held out in {flow_file} (seeds "
                              f"{missing[:5]}); add their demo folder to --demos")
    return is_val


def history_frames(t: int, n: int, first_frame: bool = False) -> np.ndarray:
    """The n history frames of a sample starting at frame t, oldest first, ending at t (frame 0 repeated
    before the episode began); with ``first_frame`` the oldest is the episode's first frame."""
    if first_frame:
        return np.concatenate([[0], np.maximum(np.arange(t - n + 2, t + 1), 0)])
    return np.maximum(np.arange(t - n + 1, t + 1), 0)


def _episode_samples(tracks_at, segments, config: FlowConfig) -> dict[str, list]:
    """The samples of one episode; ``tracks_at(t)`` gives the tracked query points of a sample starting at t."""
    out: dict[str, list] = {k: [] for k in ("flow", "visibility", "query_uv", "keyframe_t", "history_t",
                                            "segment", "start_t", "track_source")}
    for index, segment in enumerate(segments):
        for t in start_frames(segment, config.stride):
            tracks = tracks_at(int(t))
            times = keyframe_times(int(t), segment[1], config.num_keyframes, config.gamma, config.keyframe_warp)
            out["flow"].append(tracks.points[times].transpose(1, 0, 2))
            out["visibility"].append(tracks.visibility[times].T)
            out["query_uv"].append(tracks.uv[t])
            out["keyframe_t"].append(times)
            out["history_t"].append(history_frames(int(t), config.history, config.first_frame))
            out["segment"].append(index)
            out["start_t"].append(t)
            out["track_source"].append(tracks.source)
    return out


def _query_tracks(episode, config: FlowConfig, name: str):
    """``tracks_at(t)`` for one episode: the first frame's points for every sample (``query_frame="first"``),
    or points chosen afresh in each sample's start frame (``"start"``)."""
    @functools.cache  # the file's attributes ask for frame 0 again
    def at(t: int):
        return gripper_tracks(episode, config.num_points, config.tracks, config.filters, name=name, frame=t)

    if config.tracks.query_frame == "start":
        return at
    first = at(0)
    return lambda t: first


def make_flows(demo_dirs: list[str | Path], out: str | Path, config: FlowConfig, *,
               teacher_file: str | Path | None = None, val_from: str | Path | None = None, test: bool = False,
               progress: bool = True) -> FlowReport:
    """Build the flow file from one or more demo folders; written atomically (all or nothing).

    The held-out episodes are a seeded random ``config.val_fraction`` of each task's (:func:`split_per_task`), or,
    with ``val_from``, the episodes held out in that earlier flow file (:func:`split_like`). With ``test`` every
    episode is a test episode: a sealed test file, made once from seeds nothing else used, that no choice ever
    looks at; its statistics are its own samples' (a model is never trained on it)."""
    start = time.perf_counter()
    files = [f for d in demo_dirs for f in episode_files(d)]
    _check_one_resolution(files)
    if test and val_from is not None:
        raise RoboFlow4DError("--test makes every episode a test episode: leave out --val-from")
    is_val = (split_like(files, val_from) if val_from is not None
              else split_per_task(files, config.val_fraction, config.split_seed))
    split_code = np.full(len(files), SPLITS["test"]) if test else np.where(is_val, SPLITS["val"], SPLITS["train"])
    report = FlowReport(episodes=len(files),
                        track_sources_per="sample" if config.tracks.query_frame == "start" else "episode")
    samples: dict[str, list] = {}
    out = output_file(out)
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update(schema_version=FLOW_SCHEMA_VERSION, config=json.dumps(dataclasses.asdict(config)),
                       teacher=f"imported:{Path(teacher_file).name}" if teacher_file
                       else f"geometric-grid{config.teacher_grid}",
                       split_from=Path(val_from).name if val_from is not None else "")
        names, instructions = [], []
        for index, path in enumerate(tqdm(files, desc="make-flows", unit="episode", disable=not progress)):
            episode = read_episode(path)
            name = f"{path.parent.name}/{path.stem}"
            tracks_at = _query_tracks(episode, config, str(path))
            segments = atomic_segments(gripper_signal(episode.gripper_command), config.segments)
            teacher = (imported_teacher(teacher_file, path.stem, episode.num_steps + 1) if teacher_file
                       else geometric_teacher(episode, config.teacher_grid))
            group = f.create_group(f"episodes/{index}")
            group.create_dataset("rgb", data=episode.frames["rgb"], compression="gzip", compression_opts=4,
                                 chunks=(1, *episode.frames["rgb"].shape[1:]))
            group["intrinsic"] = episode.frames["intrinsic"]
            group["extrinsic"] = episode.frames["extrinsic"]
            group["teacher"] = teacher
            per_episode = _episode_samples(tracks_at, segments, config)
            first = tracks_at(0)
            sources = per_episode.pop("track_source")
            if config.tracks.query_frame == "first":
                sources = [first.source]  # one choice of points for the whole episode
            group.attrs.update(name=name, seed=episode.seed, instruction=episode.instruction,
                               split={v: k for k, v in SPLITS.items()}[int(split_code[index])],
                               track_source=",".join(sorted(set(sources))),
                               filter_counts=json.dumps(first.filter_counts), segments=json.dumps(segments))
            count = len(per_episode["start_t"])
            per_episode["episode"] = [index] * count
            per_episode["split"] = [int(split_code[index])] * count
            per_episode["instruction"] = [episode.instruction] * count
            for key, values in per_episode.items():
                samples.setdefault(key, []).extend(values)
            names.append(name)
            instructions.append(episode.instruction)
            report.segments_per_episode[len(segments)] = report.segments_per_episode.get(len(segments), 0) + 1
            for source in sources:  # counts episodes, or with query_frame "start" samples
                report.track_sources[source] = report.track_sources.get(source, 0) + 1
            for stage, removed in first.filter_counts.items():
                report.filter_removed[stage] = report.filter_removed.get(stage, 0) + removed
        if not samples.get("start_t"):
            raise RoboFlow4DError("no flow samples: every segment was shorter than --l-min; lower --l-min")
        f["episode_names"] = np.array(names, dtype=object).astype(_STR)
        dtypes = {"flow": np.float32, "visibility": np.float32, "query_uv": np.float32, "keyframe_t": np.int32,
                  "history_t": np.int32, "segment": np.int32, "start_t": np.int32, "episode": np.int32,
                  "split": np.uint8}
        for key, dtype in dtypes.items():
            f.create_dataset(key, data=np.asarray(samples[key], dtype=dtype))
        f.create_dataset("instruction", data=np.array(samples["instruction"], dtype=object), dtype=_STR)
        split = np.asarray(samples["split"])
        flow = np.asarray(samples["flow"], dtype=np.float32)
        train = flow[split == 0] if (split == 0).any() else flow
        for key, value in flow_statistics(train).items():
            f[f"stats/{key}"] = value
        report.samples = len(split)
        report.val_samples = int((split == SPLITS["val"]).sum())
        report.train_samples = int((split == SPLITS["train"]).sum())
        report.test_samples = int((split == SPLITS["test"]).sum())
    report.seconds = time.perf_counter() - start
    report.file_mb = out.stat().st_size / 2**20
    return report


def flow_statistics(flow: np.ndarray) -> dict[str, np.ndarray]:
    """Normalisation statistics of (S, N, K, 3) flows (std floored at 1e-6)."""
    displacement = flow - flow[:, :, :1]
    return {
        "position_mean": flow.reshape(-1, 3).mean(0).astype(np.float32),
        "position_std": np.maximum(flow.reshape(-1, 3).std(0), 1e-6).astype(np.float32),
        "displacement_mean": displacement.mean((0, 1)).astype(np.float32),
        "displacement_std": np.maximum(displacement.std((0, 1)), 1e-6).astype(np.float32),
    }


def _check_one_resolution(files: list[Path]) -> None:
    """Refuse episodes of more than one image size before any work: one flow file holds one camera resolution
    (the dataset stacks their frames, the world model's camera is the training split's)."""
    sizes: dict[tuple[int, int], Path] = {}
    for path in files:
        size = image_size(path)
        if size is not None:
            sizes.setdefault(size, path)
    if len(sizes) > 1:
        seen = ", ".join(f"{h}x{w} ({path})" for (h, w), path in sizes.items())
        raise RoboFlow4DError(f"the demos have images of different sizes: {seen}; collect them at one --resolution, "
                              "or make one flow file per resolution")
