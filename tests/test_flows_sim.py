"""Flow files made from real demonstrations: schema, keyframes, splits, teacher features, bad input."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from tiny import TINY

from roboflow4d.cli import main
from roboflow4d.config import FlowConfig, TrackConfig
from roboflow4d.data.dataset import FlowDataset
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.flows import make_flows
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import project

pytestmark = pytest.mark.sim


def _segments(f, episode):
    return json.loads(f[f"episodes/{episode}"].attrs["segments"])


def test_pushcube_is_one_atomic_task_and_pickcube_two(push_flows, pick_demos, tmp_path):
    with h5py.File(push_flows) as f:
        assert [len(_segments(f, i)) for i in range(len(f["episode_names"]))] == [1, 1]
    out = tmp_path / "pick.h5"
    report = make_flows([pick_demos], out, FlowConfig(val_fraction=0.0), progress=False)
    assert report.segments_per_episode == {2: 1}
    with h5py.File(out) as f:
        (_, reach_end), (grasp_start, carry_end) = _segments(f, 0)
        command = read_episode(episode_files(pick_demos)[0]).gripper_command
        assert reach_end == grasp_start == int(np.argmax(command < 0))  # the goal of "reach": the closing frame
        assert carry_end == len(command)


def test_keyframes_start_at_the_start_frame_are_monotone_and_end_at_the_segment_goal(push_flows):
    with h5py.File(push_flows) as f:
        kt, start, episode, segment = (f[k][()] for k in ("keyframe_t", "start_t", "episode", "segment"))
        assert np.all(kt[:, 0] == start)
        assert np.all(np.diff(kt, axis=1) >= 0)
        ends = np.array([_segments(f, e)[s][1] for e, s in zip(episode, segment, strict=True)])
        assert np.all(kt[:, -1] == ends)


def test_flow_is_the_tracked_points_at_the_keyframes(push_flows):
    with h5py.File(push_flows) as f:
        i = 5
        flow, uv, e, t = f["flow"][i], f["query_uv"][i], int(f["episode"][i]), int(f["start_t"][i])
        k, ext = f[f"episodes/{e}/intrinsic"][t], f[f"episodes/{e}/extrinsic"][t]
        assert flow.shape == (32, 10, 3)
        projected, _ = project(flow[:, 0], k, ext)
        np.testing.assert_allclose(projected, uv, atol=1e-3)
        assert np.linalg.norm(flow[:, -1] - flow[:, 0], axis=-1).mean() > 0.01  # the gripper moves to its goal


def test_dataset_items_and_split_by_episode(push_flows):
    train, val = FlowDataset(push_flows, "train"), FlowDataset(push_flows, "val")
    item = train[0]
    assert item["images"].shape == (2, 3, 128, 128) and 0.0 <= item["images"].min() <= item["images"].max() <= 1
    assert item["flow"].shape == (32, 10, 3) and item["visibility"].shape == (32, 10)
    assert item["query_uv"].shape == (32, 2) and item["teacher"].shape == (64,)
    assert item["instruction"] == "push the cube to the goal region"
    train_eps = {int(train[i]["episode"]) for i in range(len(train))}
    val_eps = {int(val[i]["episode"]) for i in range(len(val))}
    assert len(train_eps) == len(val_eps) == 1 and not train_eps & val_eps
    # the history ends at the start frame; at the episode start it repeats frame 0
    first = train[0]
    assert int(first["start_t"]) == 0
    np.testing.assert_array_equal(first["images"][0].numpy(), first["images"][1].numpy())


def test_dataset_items_are_their_samples_rows_of_the_file(push_flows):
    with h5py.File(push_flows) as f:
        for split in ("train", "val"):
            dataset = FlowDataset(push_flows, split)
            for item in (0, len(dataset) - 1):
                i, x = int(dataset.indices[item]), dataset[item]
                episode, start = int(f["episode"][i]), int(f["start_t"][i])
                assert (int(x["episode"]), int(x["start_t"])) == (episode, start)
                for name in ("flow", "visibility", "query_uv", "keyframe_t"):
                    np.testing.assert_array_equal(x[name].numpy(), f[name][i])
                np.testing.assert_array_equal(x["teacher"].numpy(), f[f"episodes/{episode}/teacher"][start])
                frames = np.stack([f[f"episodes/{episode}/rgb"][t] for t in f["history_t"][i]])
                pixels = (x["images"] * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
                np.testing.assert_array_equal(pixels, frames)


def test_statistics_come_from_training_samples(push_flows):
    train = FlowDataset(push_flows, "train")
    flows = np.stack([train[i]["flow"].numpy() for i in range(len(train))])
    np.testing.assert_allclose(train.stats["position_mean"].numpy(), flows.reshape(-1, 3).mean(0), atol=1e-5)
    disp = flows - flows[:, :, :1]
    np.testing.assert_allclose(train.stats["displacement_mean"].numpy(), disp.mean((0, 1)), atol=1e-5)


def test_geometric_teacher_sees_the_table_plane(push_flows):
    with h5py.File(push_flows) as f:
        teacher = f["episodes/0/teacher"][0].reshape(4, 4, 4)
    assert np.all((teacher[..., 3] >= 0) & (teacher[..., 3] <= 1))
    assert np.abs(teacher[3, :, 2]).max() < 0.02  # bottom image row: the table top, z = 0 in the world frame


def test_imported_teacher_features_are_used_and_checked(push_demos, tmp_path):
    files = episode_files(push_demos)
    teacher = tmp_path / "vggt.h5"
    with h5py.File(teacher, "w") as f:
        for path in files:
            f[path.stem] = np.full((read_episode(path, images=False).num_steps + 1, 7), 3.0, np.float32)
    out = tmp_path / "flows.h5"
    make_flows([push_demos], out, FlowConfig(), teacher_file=teacher, progress=False)
    assert FlowDataset(out, "all")[0]["teacher"].tolist() == [3.0] * 7
    with h5py.File(teacher, "a") as f:
        del f[files[1].stem]
    with pytest.raises(RoboFlow4DError, match="has no dataset 'episode_000001'"):
        make_flows([push_demos], tmp_path / "other.h5", FlowConfig(), teacher_file=teacher, progress=False)
    assert not (tmp_path / "other.h5").exists()


def test_too_many_points_stops_with_the_fix_and_leaves_no_file(push_demos, tmp_path, capsys):
    out = tmp_path / "flows.h5"
    code = main(["make-flows", "--demos", str(push_demos), "--out", str(out), "--num-points", "5000"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--num-points 5000 is more than the" in err and "lower --num-points" in err
    assert list(tmp_path.iterdir()) == []


def test_corrupt_demo_file_stops_make_flows_and_leaves_no_file(push_demos, tmp_path, capsys):
    demos = tmp_path / "demos"
    demos.mkdir()
    for path in episode_files(push_demos):
        (demos / path.name).write_bytes(path.read_bytes())
    broken = demos / "episode_000001.h5"
    broken.write_bytes(broken.read_bytes()[:5000])
    out = tmp_path / "flows.h5"
    assert main(["make-flows", "--demos", str(demos), "--out", str(out)]) == 2
    assert f"{broken} is not a readable roboflow4d episode" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))


def test_missing_or_empty_demo_folder_names_the_command(tmp_path, capsys):
    assert main(["make-flows", "--demos", str(tmp_path), "--out", str(tmp_path / "f.h5")]) == 2
    assert "no episode_*.h5 files" in capsys.readouterr().err


def test_show_flows_draws_a_picture_and_checks_the_index(push_flows, tmp_path, capsys):
    out = tmp_path / "flows.png"
    assert main(["show-flows", "--flows", str(push_flows), "--index", "3", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert main(["show-flows", "--flows", str(push_flows), "--index", "99999", "--out", str(out)]) == 2
    assert "out of range" in capsys.readouterr().err


def test_val_from_keeps_the_held_out_episodes_of_an_earlier_flow_file(push_demos, push_flows, pick_demos, tmp_path):
    with h5py.File(push_flows) as f:
        held_out = {int(g.attrs["seed"]) for g in f["episodes"].values() if g.attrs["split"] == "val"}
    assert len(held_out) == 1  # val_fraction 0.5 of the two demos
    out = tmp_path / "again.h5"
    # a split seed that alone would choose differently must not matter
    for seed in (0, 1):
        make_flows([push_demos], out, FlowConfig(val_fraction=0.0, split_seed=seed), val_from=push_flows,
                   progress=False)
        with h5py.File(out) as f:
            assert {int(g.attrs["seed"]) for g in f["episodes"].values() if g.attrs["split"] == "val"} == held_out
            assert f.attrs["split_from"] == push_flows.name
            val_episodes = {int(e) for e in f["episode"][()][f["split"][()] == 1]}
            assert {int(f[f"episodes/{e}"].attrs["seed"]) for e in val_episodes} == held_out
    with pytest.raises(RoboFlow4DError, match="another task"):
        make_flows([pick_demos], tmp_path / "pick.h5", FlowConfig(), val_from=push_flows, progress=False)


def test_val_from_refuses_demos_that_lack_its_held_out_episodes(push_demos, push_flows, tmp_path):
    only = tmp_path / "one_demo"
    only.mkdir()
    with h5py.File(push_flows) as f:
        kept = next(int(g.attrs["seed"]) for g in f["episodes"].values() if g.attrs["split"] == "train")
    for path in episode_files(push_demos):
        if read_episode(path, images=False).seed == kept:
            (only / path.name).symlink_to(path)
    with pytest.raises(RoboFlow4DError, match=r"lack 1 episode.*add their demo folder"):
        make_flows([only], tmp_path / "out.h5", FlowConfig(), val_from=push_flows, progress=False)
    assert not (tmp_path / "out.h5").exists()


def test_query_frame_start_chooses_each_samples_points_among_those_seen_at_its_start(push_demos, tmp_path):
    files = {}
    for mode in ("first", "start"):
        files[mode] = tmp_path / f"{mode}.h5"
        config = FlowConfig(val_fraction=0.5, tracks=TrackConfig(query_frame=mode))
        report = make_flows([push_demos], files[mode], config, progress=False)
        assert report.track_sources_per == {"first": "episode", "start": "sample"}[mode]
    with h5py.File(files["first"]) as first, h5py.File(files["start"]) as start:
        assert json.loads(start.attrs["config"])["tracks"]["query_frame"] == "start"
        np.testing.assert_array_equal(first["start_t"][()], start["start_t"][()])  # the same samples
        i0 = np.flatnonzero(first["start_t"][()] == 0)
        np.testing.assert_array_equal(first["flow"][i0], start["flow"][i0])  # at frame 0 the same points
        seen_first, seen_start = first["visibility"][:, :, 0], start["visibility"][:, :, 0]
        assert seen_first.mean() < 1.0  # later starts hide some of the first frame's points
        assert seen_start.mean() == 1.0
        i = int(np.argmin(seen_first.mean(1)))
        e, t = int(start["episode"][i]), int(start["start_t"][i])
        k, ext = start[f"episodes/{e}/intrinsic"][t], start[f"episodes/{e}/extrinsic"][t]
        projected, _ = project(start["flow"][i, :, 0], k, ext)
        np.testing.assert_allclose(projected, start["query_uv"][i], atol=1e-3)


def test_first_frame_flows_begin_each_history_at_the_episodes_first_frame(push_demos, push_flows, tmp_path):

    from roboflow4d.model.roboflow4d import RoboFlow4D
    from roboflow4d.model.train import TrainConfig, train_flow

    out = tmp_path / "push_first.h5"
    make_flows([push_demos], out, FlowConfig(val_fraction=0.5, first_frame=True), progress=False)
    dataset = FlowDataset(out, "train")
    with h5py.File(out) as f:
        history, start = f["history_t"][()], f["start_t"][()]
        latest = dataset.indices[np.argmax(start[dataset.indices])]  # a late start: its oldest frame is still 0
        first_rgb = f[f"episodes/{f['episode'][latest]}/rgb"][0]
    assert (history[:, 0] == 0).all() and (history[:, -1] == start).all() and start[latest] > 10
    assert dataset.first_frame and not FlowDataset(push_flows, "train").first_frame
    oldest = dataset[int(np.flatnonzero(dataset.indices == latest)[0])]["images"][0]
    np.testing.assert_array_equal((oldest.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), first_rgb)
    config = TrainConfig(steps=1, batch_size=4, warmup=1, save_every=1, eval_every=1, log_every=1)
    folder = train_flow(out, tmp_path / "run", TINY, config, progress=False)
    assert RoboFlow4D.from_pretrained(folder).config.history_first_frame  # the planner must know it too


def test_demos_of_two_image_sizes_are_refused_before_any_work(push_demos, tmp_path):
    other = tmp_path / "PushCube-v1-64"
    other.mkdir()
    source = episode_files(push_demos)[0]
    copy = other / source.name
    shutil.copy(source, copy)
    with h5py.File(copy, "r+") as f:  # the same episode at 64 x 64
        rgb = f["obs/rgb"][()][:, ::2, ::2]
        del f["obs/rgb"]
        f["obs/rgb"] = rgb
    out = tmp_path / "mixed.h5"
    with pytest.raises(RoboFlow4DError, match=r"images of different sizes: 128x128 .*, 64x64 .*; collect them at one"):
        make_flows([push_demos, other], out, FlowConfig(), progress=False)
    assert not out.exists()


def test_a_sealed_test_file_holds_only_test_episodes(push_demos, push_flows, tmp_path, capsys):
    import h5py

    from roboflow4d.data.dataset import FlowDataset

    out = tmp_path / "test.h5"
    assert main(["make-flows", "--demos", str(push_demos), "--out", str(out), "--test"]) == 0
    assert "(0 train, 0 val, " in capsys.readouterr().out
    with h5py.File(out) as f:
        assert set(f["split"][()].tolist()) == {2}
        assert {f[f"episodes/{i}"].attrs["split"] for i in range(len(f["episode_names"]))} == {"test"}
    test = FlowDataset(out, "test")
    assert len(test) == len(FlowDataset(push_flows, "all"))  # the same demos: every sample, now a test one
    with pytest.raises(RoboFlow4DError, match="has no 'train' samples"):
        FlowDataset(out, "train")
    assert main(["make-flows", "--demos", str(push_demos), "--out", str(tmp_path / "t2.h5"), "--test",
                 "--val-from", str(push_flows)]) == 2
    assert "--test makes every episode a test episode: leave out --val-from" in capsys.readouterr().err


def _contents(path) -> dict:
    """Every dataset and attribute of an HDF5 file by name (a byte comparison would also compare HDF5's object
    timestamps, which differ between two runs by design)."""
    out = {}
    with h5py.File(path, "r") as f:
        out.update({f"@{k}": v for k, v in f.attrs.items()})
        f.visititems(lambda name, obj: out.update(
            {name: obj[()], **{f"{name}@{k}": v for k, v in obj.attrs.items()}} if isinstance(obj, h5py.Dataset)
            else {f"{name}@{k}": v for k, v in obj.attrs.items()}))
    return out


def test_make_flows_interrupted_leaves_nothing_and_its_rerun_equals_an_uninterrupted_run(push_demos, tmp_path,
                                                                                         monkeypatch):
    import roboflow4d.data.flows as flows_module

    whole = tmp_path / "whole.h5"
    make_flows([push_demos], whole, FlowConfig(), progress=False)
    teacher, calls = flows_module.geometric_teacher, []

    def stop_at_the_second_episode(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C, or the SIGTERM handler's exit, half-way through the episodes
        return teacher(*args, **kwargs)

    monkeypatch.setattr(flows_module, "geometric_teacher", stop_at_the_second_episode)
    out = tmp_path / "out" / "flows.h5"
    with pytest.raises(KeyboardInterrupt):
        make_flows([push_demos], out, FlowConfig(), progress=False)
    assert list(out.parent.iterdir()) == []  # no half-written file for a later command to trust
    monkeypatch.setattr(flows_module, "geometric_teacher", teacher)
    make_flows([push_demos], out, FlowConfig(), progress=False)
    a, b = _contents(whole), _contents(out)
    assert a.keys() == b.keys() and len(a) > 20
    for key in a:
        assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key


def test_a_flow_file_damaged_mid_file_is_a_one_line_error_naming_the_fix(push_flows, tmp_path):
    damaged = tmp_path / "flows.h5"
    shutil.copy(push_flows, damaged)
    with h5py.File(damaged, "r") as f:
        chunk = f["episodes/0/rgb"].id.get_chunk_info(0)  # frame 0 of episode 0, gzip-compressed
    with damaged.open("r+b") as f:  # the middle of the chunk overwritten: the file still opens
        f.seek(chunk.byte_offset + chunk.size // 4)
        f.write(bytes(range(256)) * (chunk.size // 512))
    dataset = FlowDataset(damaged, "all")
    reads_frame_0 = (dataset._index["episode"] == 0) & (dataset._index["history_t"] == 0).any(1)
    first = int(np.flatnonzero(reads_frame_0)[0])
    with pytest.raises(RoboFlow4DError, match=r"flows.h5 is damaged: its sample \d+ cannot be read .*remake it"):
        dataset[first]
