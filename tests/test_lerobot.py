"""LeRobotDataset v3: a dataset written here directly with pyarrow and PyAV from the published layout (not by
our writer) is read, and ``export --format lerobot`` writes the same layout, read back field by field."""

from __future__ import annotations

import fractions
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from roboflow4d.data.lerobot import LeRobotDataset
from roboflow4d.errors import RoboFlow4DError

CAM = "observation.images.front"
FPS = 10


def _video(path, frames):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fractions.Fraction(FPS))
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        stream.options = {"crf": "10"}
        for image in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())


def _frames(length, seed):
    """Smooth frames (codecs keep those), 48 x 64: a 4:3 camera."""
    yy, xx = np.mgrid[0:48, 0:64]
    return np.stack([np.stack([(xx * 3 + t * 5 + seed * 40) % 256, (yy * 4 + t * 3) % 256,
                               np.full_like(xx, 60 + 20 * seed)], -1) for t in range(length)]).astype(np.uint8)


@pytest.fixture
def published(tmp_path):
    """Two episodes (lengths 4 and 3) of a 4:3 camera, 2-D state and action, as lerobot writes them."""
    root = tmp_path / "published"
    lengths = [4, 3]
    state = np.arange(7 * 2, dtype=np.float32).reshape(7, 2)
    action = -state
    index = np.arange(7)
    episode = np.repeat([0, 1], lengths)
    frame_index = np.concatenate([np.arange(n) for n in lengths])
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"observation.state": pa.array(state.tolist(), pa.list_(pa.float32())),
                             "action": pa.array(action.tolist(), pa.list_(pa.float32())),
                             "timestamp": pa.array(frame_index / FPS, pa.float32()),
                             "frame_index": frame_index, "episode_index": episode, "index": index,
                             "task_index": episode}), root / "data/chunk-000/file-000.parquet")
    _video(root / f"videos/{CAM}/chunk-000/file-000.mp4", np.concatenate([_frames(4, 0), _frames(3, 1)]))
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({
        "episode_index": [0, 1], "tasks": [["pick the cube"], ["place the cube"]], "length": lengths,
        "data/chunk_index": [0, 0], "data/file_index": [0, 0], "dataset_from_index": [0, 4],
        "dataset_to_index": [4, 7], f"videos/{CAM}/chunk_index": [0, 0], f"videos/{CAM}/file_index": [0, 0],
        f"videos/{CAM}/from_timestamp": [0.0, 0.4], f"videos/{CAM}/to_timestamp": [0.4, 0.7],
        "meta/episodes/chunk_index": [0, 0], "meta/episodes/file_index": [0, 0],
        "stats/action/mean": [[0.0, 0.0], [0.0, 0.0]]}), root / "meta/episodes/chunk-000/file-000.parquet")
    # lerobot writes its tasks from a pandas frame indexed by the task string
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": ["pick the cube", "place the cube"]}),
                   root / "meta/tasks.parquet")
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": 2, "total_frames": 7,
            "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": FPS, "splits": {"train": "0:2"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {"action": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
                         "observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
                         CAM: {"dtype": "video", "shape": [48, 64, 3], "names": ["height", "width", "channels"],
                               "info": {"video.fps": FPS, "video.codec": "h264"}},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                         "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                         "episode_index": {"dtype": "int64", "shape": [1], "names": None},
                         "index": {"dtype": "int64", "shape": [1], "names": None},
                         "task_index": {"dtype": "int64", "shape": [1], "names": None}}}
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/stats.json").write_text("{}")
    return root


def test_a_dataset_in_the_published_layout_is_read(published):
    data = LeRobotDataset(published)
    assert data.num_episodes == 2 and data.video_keys == [CAM] and data.fps == FPS
    assert data.tasks == {0: "pick the cube", 1: "place the cube"}
    second = data.episode(1)
    assert second.tasks == ["place the cube"] and second.length == 3
    np.testing.assert_array_equal(second.features["observation.state"], np.arange(8, 14).reshape(3, 2))
    np.testing.assert_array_equal(second.features["frame_index"], [[0], [1], [2]])
    frames = second.videos[CAM]
    assert frames.shape == (3, 48, 64, 3)
    assert np.abs(frames.astype(int) - _frames(3, 1)).mean() < 3  # its own frames, not the first episode's
    assert np.abs(data.episode(0).videos[CAM].astype(int) - _frames(4, 0)).mean() < 3


def test_a_dataset_with_a_missing_piece_is_refused_with_what_is_missing(published):
    (published / f"videos/{CAM}/chunk-000/file-000.mp4").unlink()
    with pytest.raises(RoboFlow4DError, match="the video .* of episode 0 is missing"):
        LeRobotDataset(published).episode(0)
    info = json.loads((published / "meta/info.json").read_text())
    (published / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(RoboFlow4DError, match="codebase_version v1.6; this reads v3.0 and v2.1"):
        LeRobotDataset(published)
    (published / "meta/info.json").unlink()
    with pytest.raises(RoboFlow4DError, match="is not a LeRobot dataset: meta/info.json is missing"):
        LeRobotDataset(published)


@pytest.mark.sim
def test_export_writes_the_published_layout_and_reads_back(push_demos, push_flows, published, tmp_path):
    from roboflow4d.cli import main
    from roboflow4d.data.episodes import episode_files, read_episode
    from roboflow4d.data.export_lerobot import plans_per_frame

    out = tmp_path / "exported"
    assert main(["export", "--format", "lerobot", "--demos", str(push_demos), "--flows", str(push_flows),
                 "--out", str(out)]) == 0
    ours, theirs = (json.loads((root / "meta/info.json").read_text()) for root in (out, published))
    assert set(ours) == set(theirs)  # info.json field by field
    for key in ("codebase_version", "data_path", "video_path", "chunks_size"):
        assert ours[key] == theirs[key]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert ours["features"][key] == theirs["features"][key]
    columns = [set(pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").column_names) - {
        c for c in pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").column_names
        if c.startswith(("stats/", "videos/"))} for root in (out, published)]
    assert columns[0] == columns[1]
    data_columns = [set(pq.read_table(root / "data/chunk-000/file-000.parquet").column_names) for root in (out,)]
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= data_columns[0]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count"}

    data = LeRobotDataset(out)
    files = episode_files(push_demos)
    plans = plans_per_frame(push_flows, [f.stem for f in files])
    assert data.num_episodes == len(files)
    for position, path in enumerate(files):
        ep, back = read_episode(path), data.episode(position)
        t = ep.num_steps
        assert back.tasks == [ep.instruction] and back.length == t
        np.testing.assert_array_equal(back.features["action"], ep.actions)
        np.testing.assert_array_equal(back.features["observation.state"][:, :9], ep.frames["qpos"][:t])
        np.testing.assert_array_equal(back.features["observation.camera.extrinsic"], ep.frames["extrinsic"][:t])
        plan, valid = plans[path.stem]
        n = min(t, len(plan))
        np.testing.assert_array_equal(back.features["observation.flow_plan"][:n], plan[:n])
        assert back.features["observation.flow_plan_valid"][:n, 0].tolist() == valid[:n].tolist()
        assert valid[0] and back.features["observation.flow_plan_valid"].dtype == bool
        video = back.videos[f"observation.images.{ep.camera}"].astype(float)
        mse = ((video - ep.frames["rgb"][:t]) ** 2).mean()
        assert 10 * np.log10(255**2 / mse) > 30  # PSNR in dB: the frames, lossy-coded
    with pytest.raises(RoboFlow4DError, match="exists and is not empty: give a new --out"):
        from roboflow4d.data.export_lerobot import export_lerobot

        export_lerobot(push_demos, out, progress=False)


def test_a_v21_dataset_is_read_episode_by_episode(tmp_path):
    root = tmp_path / "v21"
    (root / "meta").mkdir(parents=True)
    (root / "meta/tasks.jsonl").write_text('{"task_index": 0, "task": "stack the cups"}\n')
    (root / "meta/episodes.jsonl").write_text('{"episode_index": 0, "tasks": ["stack the cups"], "length": 3}\n'
                                              '{"episode_index": 1, "tasks": ["stack the cups"], "length": 2}\n')
    for e, n in ((0, 3), (1, 2)):
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"observation.state": pa.array([[float(e), float(i)] for i in range(n)],
                                                               pa.list_(pa.float32())),
                                 "timestamp": pa.array([i / FPS for i in range(n)], pa.float32()),
                                 "frame_index": list(range(n)), "episode_index": [e] * n, "index": list(range(n)),
                                 "task_index": [0] * n}), root / f"data/chunk-000/episode_{e:06d}.parquet")
        _video(root / f"videos/chunk-000/{CAM}/episode_{e:06d}.mp4", _frames(n, e))
    (root / "meta/info.json").write_text(json.dumps({
        "codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {"observation.state": {"dtype": "float32", "shape": [2]},
                     CAM: {"dtype": "video", "shape": [48, 64, 3]}}}))
    data = LeRobotDataset(root)
    second = data.episode(1)
    assert data.num_episodes == 2 and second.tasks == ["stack the cups"]
    np.testing.assert_array_equal(second.features["observation.state"], [[1, 0], [1, 1]])
    assert second.videos[CAM].shape == (2, 48, 64, 3)
    assert np.abs(second.videos[CAM].astype(int) - _frames(2, 1)).mean() < 3
