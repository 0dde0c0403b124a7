"""LeRobotDataset v3 on disk, read and written with pyarrow and PyAV (no lerobot package); v2.1 is read too
(one data and one video file per episode, ``meta/episodes.jsonl`` and ``meta/tasks.jsonl``).

The layout (``codebase_version`` "v3.0"), relative to the dataset root:

- ``meta/info.json``: ``codebase_version``, ``fps``, ``robot_type``, ``total_episodes``, ``total_frames``,
  ``total_tasks``, ``chunks_size``, ``data_files_size_in_mb``, ``video_files_size_in_mb``, ``splits``, the
  path templates ``data_path`` (``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``) and
  ``video_path`` (``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4``), and ``features``:
  per key its ``dtype`` (``float32``, ``int64``, ``bool``, ``string``, ``video``, ``image``), ``shape`` and
  ``names`` (a video's also ``info``: codec, pixel format, fps);
- ``meta/tasks.parquet``: ``task_index`` and the task string (a ``task`` column, or the pandas index
  lerobot writes);
- ``meta/episodes/chunk-*/file-*.parquet``: one row per episode: ``episode_index``, ``tasks``, ``length``,
  ``dataset_from_index`` / ``dataset_to_index`` (its rows of the data files), ``data/chunk_index`` /
  ``data/file_index``, and per video key ``videos/KEY/chunk_index``, ``file_index``, ``from_timestamp``,
  ``to_timestamp`` (its span of a video file that holds several episodes), then ``stats/KEY/STAT``;
- ``data/chunk-*/file-*.parquet``: one row per frame: the non-video features (arrays as lists) and
  ``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``;
- ``videos/KEY/chunk-*/file-*.mp4``: the frames of several episodes one after another;
- ``meta/stats.json``: per feature ``min``, ``max``, ``mean``, ``std``, ``count`` (images per channel, in
  [0, 1]).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from roboflow4d.errors import RoboFlow4DError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INDEX_FEATURES = {  # every frame's bookkeeping columns
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
NUMERIC = {"float32": np.float32, "float64": np.float64, "int64": np.int64, "int32": np.int32, "bool": np.bool_}


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover - a dependency
        raise RoboFlow4DError("LeRobot datasets need the lerobot extra: pip install -e '.[lerobot]'") from err
    return pa, pq


def _av():
    try:
        import av
    except ImportError as err:  # pragma: no cover - a dependency
        raise RoboFlow4DError("LeRobot videos need the lerobot extra (PyAV): pip install -e '.[lerobot]'") from err
    return av


@dataclass
class LeRobotEpisode:
    index: int
    tasks: list[str]
    features: dict[str, np.ndarray]  # per non-video key: (T, *shape)
    videos: dict[str, np.ndarray] = field(default_factory=dict)  # per video key: (T, H, W, 3) uint8

    @property
    def length(self) -> int:
        return len(self.features["timestamp"])


def column_array(column, shape: list[int], dtype: str) -> np.ndarray:
    """A parquet column of fixed-shape values -> (rows, *shape), whether stored as scalars, (nested)
    variable lists or fixed-size lists."""
    pa, _ = _pyarrow()
    array = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    rows = len(array)
    while pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or \
            pa.types.is_fixed_size_list(array.type):
        array = array.flatten()
    values = np.asarray(array.to_numpy(zero_copy_only=False))
    size = math.prod(shape)
    if values.size != rows * size:
        raise RoboFlow4DError(f"a column of shape {shape} holds {values.size} values for {rows} rows")
    return values.reshape(rows, *shape).astype(NUMERIC.get(dtype, values.dtype))


class LeRobotDataset:
    """A LeRobotDataset v3 folder, read lazily: metadata at once, an episode's rows and frames on demand."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise RoboFlow4DError(f"{self.root} is not a LeRobot dataset: meta/info.json is missing")
        try:
            self.info = json.loads(info_path.read_text())
        except ValueError as err:
            raise RoboFlow4DError(f"{info_path} is not JSON ({err})") from err
        self.version = str(self.info.get("codebase_version", "?"))
        if not self.version.startswith(("v3", "v2.1")):
            raise RoboFlow4DError(f"{self.root} is a LeRobot dataset of codebase_version {self.version}; this reads "
                                  "v3.0 and v2.1 (convert it with lerobot's conversion scripts)")
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise RoboFlow4DError(f"{info_path} lacks {key!r}: is it a LeRobot info file?")
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.video_keys = [k for k, v in self.features.items() if v.get("dtype") == "video"]
        if self.version.startswith("v2"):
            self.tasks, self.episodes = self._read_v21()
        else:
            self.tasks = self._read_tasks()
            self.episodes = self._read_episodes()
        self._data_cache: dict[Path, object] = {}

    def _read_tasks(self) -> dict[int, str]:
        _, pq = _pyarrow()
        path = self.root / "meta" / "tasks.parquet"
        if not path.is_file():
            raise RoboFlow4DError(f"{self.root}: meta/tasks.parquet is missing")
        table = pq.read_table(path)
        names = table.column_names
        text = next((n for n in ("task", "__index_level_0__") if n in names), None)
        if text is None or "task_index" not in names:
            raise RoboFlow4DError(f"{path}: expected the columns task_index and task, found {names}")
        return dict(zip(table["task_index"].to_pylist(), table[text].to_pylist(), strict=True))

    def _read_episodes(self) -> list[dict]:
        pa, pq = _pyarrow()
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise RoboFlow4DError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
        needed = ["episode_index", "length", "dataset_from_index", "dataset_to_index"]
        for key in self.video_keys:
            needed += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        missing = [c for c in needed if c not in table.column_names]
        if missing:
            raise RoboFlow4DError(f"{self.root}: the episodes metadata lacks {', '.join(missing)}")
        keep = [c for c in table.column_names if not c.startswith("stats/")]
        rows = sorted(table.select(keep).to_pylist(), key=lambda r: r["episode_index"])
        for row in rows:  # each episode's own files; without data/chunk_index, its rows are looked for in all
            chunked = row.get("data/chunk_index") is not None
            row["_data_path"] = self.info["data_path"].format(
                chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]) if chunked else None
            for key in self.video_keys:
                row[f"_video_path/{key}"] = self.info.get("video_path", VIDEO_PATH).format(
                    video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                    file_index=row[f"videos/{key}/file_index"])
        return rows

    def _read_v21(self) -> tuple[dict[int, str], list[dict]]:
        """v2.1: ``meta/tasks.jsonl``, ``meta/episodes.jsonl`` and one data and video file per episode; its
        episodes as v3 metadata rows that name their own files (a video holds its episode alone)."""
        def lines(name: str) -> list[dict]:
            path = self.root / "meta" / name
            if not path.is_file():
                raise RoboFlow4DError(f"{self.root}: meta/{name} is missing")
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

        tasks = {int(t["task_index"]): str(t["task"]) for t in lines("tasks.jsonl")}
        chunk = int(self.info.get("chunks_size", 1000))
        rows = []
        for e in sorted(lines("episodes.jsonl"), key=lambda r: r["episode_index"]):
            index, length = int(e["episode_index"]), int(e["length"])
            names = {"episode_chunk": index // chunk, "episode_index": index}
            row = {"episode_index": index, "tasks": list(e.get("tasks", [])), "length": length,
                   "_data_path": self.info["data_path"].format(**names)}
            for key in self.video_keys:
                row[f"_video_path/{key}"] = self.info["video_path"].format(video_key=key, **names)
                row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"] = 0.0, length / self.fps
            rows.append(row)
        return tasks, rows

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def _rows(self, meta: dict):
        """The episode's frame rows, from the data file its metadata names (or, lacking that, any)."""
        pa, pq = _pyarrow()
        if meta["_data_path"] is not None:
            paths = [self.root / meta["_data_path"]]
        else:
            paths = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
            if not paths:
                raise RoboFlow4DError(f"{self.root}: no data/chunk-*/file-*.parquet")
        tables = []
        for path in paths:
            if not path.is_file():
                raise RoboFlow4DError(f"{self.root}: episode {meta['episode_index']}'s data file {path} is missing")
            if path not in self._data_cache:
                self._data_cache = {path: pq.read_table(path)}  # one file at a time in memory
            table = self._data_cache[path]
            tables.append(table.filter(pa.compute.equal(table["episode_index"], meta["episode_index"])))
        return pa.concat_tables(tables).sort_by("frame_index")

    def episode(self, position: int, *, videos: bool = True) -> LeRobotEpisode:
        """The ``position``-th episode (in episode_index order): its features and decoded video frames."""
        meta = self.episodes[position]
        rows = self._rows(meta)
        length = int(meta["length"])
        if rows.num_rows != length:
            raise RoboFlow4DError(f"{self.root}: episode {meta['episode_index']} has {rows.num_rows} data rows, its "
                                  f"metadata says length {length}")
        features = {}
        for key, spec in self.features.items():
            if spec.get("dtype") in ("video", "image", "string") or key not in rows.column_names:
                continue
            features[key] = column_array(rows[key], list(spec.get("shape", [1])), spec["dtype"])
        if "timestamp" not in features:
            features["timestamp"] = column_array(rows["timestamp"], [1], "float32")
        tasks = meta.get("tasks") or [self.tasks.get(int(rows["task_index"][0].as_py()), "")]
        out = LeRobotEpisode(int(meta["episode_index"]), list(tasks), features)
        if videos:
            for key in self.video_keys:
                out.videos[key] = self._frames(key, meta, length)
        return out

    def _frames(self, key: str, meta: dict, length: int) -> np.ndarray:
        path = self.root / meta[f"_video_path/{key}"]
        if not path.is_file():
            raise RoboFlow4DError(f"{self.root}: the video {path} of episode {meta['episode_index']} is missing")
        start, stop = float(meta[f"videos/{key}/from_timestamp"]), float(meta[f"videos/{key}/to_timestamp"])
        frames = decode_span(path, start, stop, self.fps)
        if len(frames) != length:
            raise RoboFlow4DError(f"{path}: {len(frames)} frames between {start:g} s and {stop:g} s for episode "
                                  f"{meta['episode_index']} of {length} rows")
        return frames


def decode_span(path: Path, start: float, stop: float, fps: float) -> np.ndarray:
    """The RGB frames (F, H, W, 3) uint8 of a video whose timestamps lie in [start, stop) (half a frame of
    slack either side)."""
    av = _av()
    slack = 0.5 / fps
    out = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if start > slack:
            container.seek(int(max(start - 1.0, 0) / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time)
            if t < start - slack:
                continue
            if t >= stop - slack:
                break
            out.append(frame.to_ndarray(format="rgb24"))
    return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)


def encode_video(path: Path, frames: np.ndarray, fps: float, *, codec: str = "libx264", crf: int = 18) -> dict:
    """Write (F, H, W, 3) uint8 frames as an mp4; the feature ``info`` lerobot records for it."""
    import fractions

    av = _av()
    h, w = frames.shape[1:3]
    path.parent.mkdir(parents=True, exist_ok=True)
    pix_fmt = "yuv420p" if h % 2 == 0 and w % 2 == 0 else "yuv444p"
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fractions.Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        stream.options = {"crf": str(crf)} if codec in ("libx264", "libsvtav1", "hevc") else {}
        for image in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
        codec_name = stream.codec_context.name
    return {"video.height": int(h), "video.width": int(w), "video.codec": codec_name, "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}


def _stats(values: np.ndarray, *, image: bool = False) -> dict:
    """min, max, mean, std and count of a feature over its frames; an image's per channel, in [0, 1], shaped
    (3, 1, 1) as lerobot keeps them."""
    if image:
        x, shape = values.reshape(-1, 3).astype(np.float64) / 255.0, (3, 1, 1)
    else:
        x, shape = values.reshape(len(values), -1).astype(np.float64), values.shape[1:] or (1,)
    return {"min": x.min(0).reshape(shape).tolist(), "max": x.max(0).reshape(shape).tolist(),
            "mean": x.mean(0).reshape(shape).tolist(), "std": x.std(0).reshape(shape).tolist(),
            "count": [len(values)]}


def _fixed_shape_column(values: np.ndarray):
    """(rows, *shape) -> a pyarrow column: a scalar per row for shape (1,), else nested fixed-size lists."""
    pa, _ = _pyarrow()
    if values.ndim == 2 and values.shape[1] == 1:
        return pa.array(values[:, 0])
    array = pa.array(values.reshape(-1))
    for size in reversed(values.shape[1:]):
        array = pa.FixedSizeListArray.from_arrays(array, size)
    return array


@dataclass
class EpisodeToWrite:
    task: str
    features: dict[str, np.ndarray]  # per key (T, *shape), the feature's dtype
    videos: dict[str, np.ndarray] = field(default_factory=dict)  # per key (T, H, W, 3) uint8


def write_lerobot(root: str | Path, episodes: list[EpisodeToWrite], *, fps: float, features: dict[str, dict],
                  robot_type: str = "unknown", codec: str = "libx264") -> Path:
    """Write ``episodes`` as one LeRobotDataset v3 (one data file, one video file per camera), into a new
    folder that takes the name ``root`` only once complete. ``features``: the non-index features, each
    ``{"dtype", "shape", "names"}`` (video keys get their ``info`` here)."""
    from roboflow4d.fileio import new_folder

    pa, pq = _pyarrow()
    if not episodes:
        raise RoboFlow4DError("no episodes to write")
    task_index = {t: i for i, t in enumerate(dict.fromkeys(e.task for e in episodes))}
    features = {k: dict(v) for k, v in features.items()}
    video_keys = [k for k, v in features.items() if v["dtype"] == "video"]
    # per feature, each episode's (T, *shape) values: the data columns, or a camera's frames
    values: dict[str, list[np.ndarray]] = {k: [] for k in features}
    index_columns: dict[str, list[np.ndarray]] = {k: [] for k in INDEX_FEATURES}
    rows, start = [], 0
    for e, episode in enumerate(episodes):
        length = len(next(iter(episode.features.values())))
        for key in features:
            if key in video_keys:
                column = episode.videos[key]
                if len(column) != length:
                    raise RoboFlow4DError(f"episode {e}: {len(column)} frames of {key} for {length} rows")
            else:
                column = np.asarray(episode.features[key], dtype=NUMERIC[features[key]["dtype"]])
                if column.shape != (length, *features[key]["shape"]) and column.shape != (length,):
                    raise RoboFlow4DError(f"episode {e}: {key} has shape {column.shape}, expected "
                                          f"({length}, {', '.join(map(str, features[key]['shape']))})")
                column = column.reshape(length, *features[key]["shape"])
            values[key].append(column)
        index_columns["timestamp"].append((np.arange(length) / fps).astype(np.float32))
        index_columns["frame_index"].append(np.arange(length, dtype=np.int64))
        index_columns["episode_index"].append(np.full(length, e, np.int64))
        index_columns["index"].append(np.arange(start, start + length, dtype=np.int64))
        index_columns["task_index"].append(np.full(length, task_index[episode.task], np.int64))
        row = {"episode_index": e, "tasks": [episode.task], "length": length, "data/chunk_index": 0,
               "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + length}
        for key in video_keys:  # every camera's video holds the episodes one after another
            row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                        f"videos/{key}/from_timestamp": start / fps,
                        f"videos/{key}/to_timestamp": (start + length) / fps})
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        for key in features:
            for stat, value in _stats(values[key][-1], image=key in video_keys).items():
                row[f"stats/{key}/{stat}"] = np.asarray(value, np.float64).reshape(-1).tolist()
        rows.append(row)
        start += length
    with new_folder(root) as tmp:
        data = {k: _fixed_shape_column(np.concatenate(v)) for k, v in values.items() if k not in video_keys}
        data.update({k: pa.array(np.concatenate(v)) for k, v in index_columns.items()})
        path = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True)
        pq.write_table(pa.table(data), path)
        for key in video_keys:
            features[key]["info"] = encode_video(tmp / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                                                 np.concatenate(values[key]), fps, codec=codec)
        path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(rows), path)
        pq.write_table(pa.table({"task_index": list(task_index.values()), "task": list(task_index)}),
                       tmp / "meta" / "tasks.parquet")
        stats = {k: _stats(np.concatenate(v), image=k in video_keys) for k, v in values.items()}
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
                "total_frames": start, "total_tasks": len(task_index), "chunks_size": 1000,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
                "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if video_keys else None, "features": {**features, **INDEX_FEATURES}}
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    return Path(root)
