"""End-to-end on the real simulator: demonstrations, their ground truth, resumption and bad input."""

import json

import h5py
import numpy as np
import pytest

from roboflow4d.cli import main
from roboflow4d.config import CollectConfig
from roboflow4d.data.collect import MANIFEST, collect
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.errors import RoboFlow4DError

pytestmark = pytest.mark.sim


def test_episode_holds_every_per_step_record(push_demos):
    ep = read_episode(episode_files(push_demos)[0])
    t = ep.num_steps
    assert 40 < t < 200
    assert ep.frames["rgb"].shape == (t + 1, 128, 128, 3) and ep.frames["rgb"].dtype == np.uint8
    assert ep.frames["depth"].shape == ep.frames["segmentation"].shape == (t + 1, 128, 128)
    assert ep.frames["intrinsic"].shape == (t + 1, 3, 3) and ep.frames["extrinsic"].shape == (t + 1, 3, 4)
    assert ep.frames["qpos"].shape == ep.frames["qvel"].shape == (t + 1, 9)
    assert ep.frames["tcp_pose"].shape == (t + 1, 7)
    assert ep.actions.shape == (t, 8) and ep.control_mode == "pd_joint_pos"
    assert ep.success[-1] and ep.instruction == "push the cube to the goal region"
    # the finger opening is the sum of the two finger joints; PushCube closes the gripper first
    np.testing.assert_allclose(ep.frames["finger_opening"], ep.frames["qpos"][:, -2:].sum(1), atol=1e-6)
    assert np.all(ep.gripper_command < 0)
    assert (ep.frames["depth"] > 0).mean() > 0.5


def test_collect_report_lists_kept_seeds(push_demos):
    manifest = json.loads((push_demos / MANIFEST).read_text())
    assert manifest["kept"] == [0, 1]
    assert manifest["config"]["env_id"] == "PushCube-v1"


def test_interrupted_collection_resumes_to_the_same_episodes(tmp_path, monkeypatch):
    from roboflow4d.envs import maniskill

    config = CollectConfig(env_id="PushCube-v1", num_demos=3, seed=0)
    straight_dir = tmp_path / "straight"
    collect(config, straight_dir, progress=False)
    real_replay = maniskill.replay
    calls = {"n": 0}

    def replay_then_interrupt(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # Ctrl-C while the third episode is being recorded
        return real_replay(*args, **kwargs)

    monkeypatch.setattr(maniskill, "replay", replay_then_interrupt)
    run = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        collect(config, run, progress=False)
    assert sorted(p.name for p in run.iterdir()) == [MANIFEST, "episode_000000.h5", "episode_000001.h5"]
    (run / "episode_000002.h5.tmp").write_bytes(b"half-written by a killed run")

    monkeypatch.setattr(maniskill, "replay", real_replay)
    report = collect(config, run, progress=False)  # seed 2 now replays in a simulator that replayed nothing before
    assert report.kept == [0, 1, 2]
    names = [f"episode_00000{i}.h5" for i in range(3)]
    assert sorted(p.name for p in run.iterdir()) == [MANIFEST, *names]
    for name in names:  # byte for byte the same arrays
        resumed, straight = read_episode(run / name), read_episode(straight_dir / name)
        np.testing.assert_array_equal(resumed.actions, straight.actions)
        for key in straight.frames:
            np.testing.assert_array_equal(resumed.frames[key], straight.frames[key], err_msg=f"{name} {key}")

    # a finished folder is not touched again; other settings on the same folder are refused
    mtime = (run / "episode_000000.h5").stat().st_mtime_ns
    assert collect(config, run, progress=False).kept == [0, 1, 2]
    assert (run / "episode_000000.h5").stat().st_mtime_ns == mtime
    with pytest.raises(RoboFlow4DError, match="resolution=128"):
        collect(CollectConfig(env_id="PushCube-v1", num_demos=3, resolution=64), run, progress=False)


def test_two_workers_collect_what_one_process_does(push_demos, tmp_path):
    config = CollectConfig(env_id="PushCube-v1", num_demos=3, seed=0)
    report = collect(config, tmp_path, progress=False, workers=2)
    # the workers ran ahead to seed 3 while seed 2 was recorded; one process stops at 2, so 3 is dropped
    assert report.kept == [0, 1, 2] and json.loads((tmp_path / MANIFEST).read_text())["kept"] == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.glob("episode_*")) == [f"episode_00000{i}.h5" for i in range(3)]
    for name in ("episode_000000.h5", "episode_000001.h5"):  # the same arrays as the one-process fixture's
        mine, theirs = read_episode(tmp_path / name), read_episode(push_demos / name)
        np.testing.assert_array_equal(mine.actions, theirs.actions)
        for key in theirs.frames:
            np.testing.assert_array_equal(mine.frames[key], theirs.frames[key], err_msg=f"{name} {key}")
    with pytest.raises(RoboFlow4DError, match="--workers must be at least 1"):
        collect(config, tmp_path, progress=False, workers=0)


def test_a_seed_is_planned_the_same_whatever_was_planned_before_it():
    from roboflow4d.envs import maniskill

    plans = []
    for before in ([], [51]):  # after seed 51, seed 52's plan differed (and seed 51's own after other seeds)
        env = maniskill.make_env("PickCube-v1", render=False, sim_backend="cpu", control_mode="pd_joint_pos",
                                 robot="panda")
        try:
            for seed in before:
                maniskill.plan_demo(env, seed)
            plans.append(maniskill.plan_demo(env, 52))
        finally:
            env.close()
    assert plans[0] is not None
    np.testing.assert_array_equal(plans[1], plans[0])


def test_unknown_env_and_zero_demos_are_refused_before_any_output(tmp_path, capsys):
    assert main(["collect", "--env", "PushCub-v1", "--out", str(tmp_path / "a")]) == 2
    assert "unknown or unsupported env id 'PushCub-v1'" in capsys.readouterr().err
    assert main(["collect", "--env", "PushCube-v1", "--num-demos", "0", "--out", str(tmp_path / "b")]) == 2
    assert "--num-demos must be at least 1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_truncated_episode_file_is_named_with_the_fix(push_demos, tmp_path):
    src = episode_files(push_demos)[0]
    bad = tmp_path / src.name
    bad.write_bytes(src.read_bytes()[: src.stat().st_size // 3])
    with pytest.raises(RoboFlow4DError, match=f"{bad}.*delete .* re-run `roboflow4d collect`"):
        read_episode(bad)
    # a complete HDF5 file whose datasets disagree in length (an episode cut short)
    short = tmp_path / "short.h5"
    short.write_bytes(src.read_bytes())
    with h5py.File(short, "a") as f:
        data = f["success"][()]
        del f["success"]
        f["success"] = data[:-5]
    with pytest.raises(RoboFlow4DError, match="inconsistent lengths in success"):
        read_episode(short)


def test_the_pickcube_goal_marker_is_rendered_unless_asked_to_stay_hidden():

    from roboflow4d.envs.maniskill import make_env, observe

    green = {}
    for show in (False, True):
        env = make_env("PickCube-v1", render=True, show_goal=show)
        try:
            obs, _ = env.reset(seed=1)
            rgb = observe(env, obs)["rgb"].astype(int)
        finally:
            env.close()
        green[show] = int(((rgb[..., 1] > 150) & (rgb[..., 0] < 80) & (rgb[..., 2] < 80)).sum())
    assert green[False] == 0 and green[True] > 10


def test_sigterm_stops_a_command_with_a_word_on_what_is_kept(tmp_path):
    from stopping import stop_when

    code, err = stop_when(["collect", "--env", "PushCube-v1", "--num-demos", "50", "--out", str(tmp_path / "demos")],
                          lambda: any((tmp_path / "demos").glob("episode_*.h5")))  # well under way
    assert code == 143
    assert "roboflow4d collect: terminated; finished work is kept, re-run the same command to continue" in err
    kept = list((tmp_path / "demos").glob("episode_*.h5"))
    assert 1 <= len(kept) < 50 and all(read_episode(p).success[-1] for p in kept)  # whole episodes only
