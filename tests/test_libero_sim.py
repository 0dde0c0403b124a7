"""The LIBERO adapter on the real benchmark (libero_object/0): initial states, cameras, gripper ground truth,
the scripted expert, the official demonstration schema, and the closed-loop environment."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO is an extra: make setup-libero")

from roboflow4d.errors import RoboFlow4DError  # noqa: E402
from roboflow4d.geometry import project, transform_each  # noqa: E402

pytestmark = pytest.mark.sim
ENV = "libero_object/0"


@pytest.fixture(scope="module")
def scene():
    from roboflow4d.envs.libero import LiberoScene

    s = LiberoScene(ENV)
    yield s
    s.close()


@pytest.fixture(scope="module")
def rollout(scene):
    """The expert's first 6 steps from placement seed 0."""
    from roboflow4d.envs.libero_expert import run_expert

    scene.reset_random(0)
    return run_expert(scene, max_steps=6)


def test_task_comes_from_the_benchmark_with_its_instruction_budget_and_50_initial_states():
    from roboflow4d.envs.libero import get_task

    task = get_task(ENV)
    assert task.instruction == "pick up the alphabet soup and place it in the basket"
    assert task.max_steps == 280
    assert task.init_states().shape == (50, 110)
    with pytest.raises(RoboFlow4DError, match="libero_object has tasks 0..9"):
        get_task("libero_object/10")
    with pytest.raises(RoboFlow4DError, match="e.g. libero_object/0"):
        get_task("libero_objects/1")


def test_reset_to_an_initial_state_is_deterministic_whatever_ran_before(scene):
    scene.reset(3)
    first = scene.get_state()
    scene.reset(0)
    for _ in range(15):
        scene.step(np.array([0.8, 0.2, -0.5, 0, 0, 0.3, 1.0]))
    scene.reset(3)
    np.testing.assert_array_equal(scene.get_state(), first)
    scene.reset(4)
    assert np.abs(scene.get_state() - first).max() > 1e-3  # another initial state is another scene


def test_a_signal_during_a_reset_stops_the_reset(scene, monkeypatch):
    """LIBERO's own reset retries on any exception: Ctrl-C or SIGTERM in the middle of one was lost (or looped
    for ever on a half-rebuilt simulator) instead of stopping the episode."""
    real, calls = scene.env.env.reset, []

    def interrupted_once():
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return real()

    monkeypatch.setattr(scene.env.env, "reset", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        scene.reset(0)
    assert len(calls) == 1
    monkeypatch.undo()
    scene.reset(0)  # and the scene still works


def test_projected_gripper_points_land_on_the_gripper_in_the_agentview(scene):
    scene.reset(0)
    frame = scene.observe(lazy=False)
    assert frame["rgb"].shape == (128, 128, 3) and frame["rgb"].dtype == np.uint8
    mesh = scene.gripper_mesh_points(200, seed=0)  # (L, M, 3) link frame
    world = np.concatenate([transform_each(mesh[i], np.repeat(frame["link_poses"][None, i], len(mesh[i]), 0))
                            for i in range(len(mesh))])
    uv, z = project(world[None], frame["intrinsic"][None], frame["extrinsic"][None])
    cols, rows = uv[0, :, 0].astype(int), uv[0, :, 1].astype(int)
    inside = (rows >= 0) & (rows < 128) & (cols >= 0) & (cols < 128)
    assert inside.mean() > 0.95  # the gripper is in view at the start
    depth = frame["depth"][rows[inside], cols[inside]] * 1e-3
    seen = np.abs(depth - z[0, inside]) < 0.01  # the camera sees this point (not hidden behind another)
    labels = frame["segmentation"][rows[inside], cols[inside]][seen]
    assert seen.sum() > 100
    assert np.isin(labels, scene.link_seg_ids).mean() > 0.9
    # and the gripper pixels of the image are where the points project
    mask = np.isin(frame["segmentation"], scene.link_seg_ids)
    assert mask.sum() > 100
    centre = np.argwhere(mask).mean(0)
    assert np.linalg.norm(centre - np.array([rows[inside].mean(), cols[inside].mean()])) < 6


def test_lazy_frames_render_the_image_of_their_own_moment(scene):
    scene.reset(1)
    early = scene.observe()  # not rendered yet
    scene.step(np.array([1.0, 0, 0, 0, 0, 0, -1.0]))
    scene.step(np.array([1.0, 0, 0, 0, 0, 0, -1.0]))
    late = scene.observe(lazy=False)
    state_now = scene.get_state()
    early_rgb = early["rgb"]  # rendered now, from the earlier state
    np.testing.assert_array_equal(scene.get_state(), state_now)  # rendering put the simulator back
    scene.reset(1)
    np.testing.assert_array_equal(scene.observe(lazy=False)["rgb"], early_rgb)
    assert np.abs(early_rgb.astype(int) - late["rgb"]).mean() > 0.1  # the arm moved in between
    scene.wrist = True
    try:
        wrist = scene.observe()["wrist_rgb"]
    finally:
        scene.wrist = False
    assert wrist.shape == (128, 128, 3) and np.abs(wrist.astype(int) - late["rgb"]).mean() > 10  # another view


def test_the_scripted_expert_solves_the_task_from_a_random_placement(scene):
    from roboflow4d.envs.libero_expert import run_expert

    scene.reset_random(0)
    result = run_expert(scene, max_steps=scene.task.max_steps)
    assert result.succeeded and result.success[-1]
    assert result.actions.shape == (len(result.success), 7)
    assert len(result.states) == len(result.actions) + 1
    closes = result.actions[:, -1] > 0
    # comes open and grasps; the rollout ends at the task's success, which LIBERO may count while the can,
    # still held, already touches the basket's inside
    assert closes.any() and not closes[0]


def test_the_official_schema_file_round_trips_and_imports_to_the_same_frames(scene, rollout, tmp_path):
    from roboflow4d.config import CollectConfig
    from roboflow4d.data.collect_libero import _episode, import_libero_file, official_demo, write_official_file
    from roboflow4d.data.episodes import read_episode, write_episode
    from roboflow4d.data.libero_hdf5 import read_demos, read_info

    mesh = scene.gripper_mesh_points(16, seed=0)
    episode = _episode(scene, CollectConfig(env_id=ENV, mesh_points_per_link=16), 0, rollout.actions,
                       rollout.states, rollout.success, mesh)
    write_episode(tmp_path / "episode_000000.h5", episode)
    again = read_episode(tmp_path / "episode_000000.h5")
    assert again.gripper_sign == -1.0 and again.camera == "agentview"
    np.testing.assert_array_equal(again.sim_states, rollout.states)
    np.testing.assert_array_equal(again.gripper_command, -rollout.actions[:, -1])

    path = write_official_file(tmp_path, scene.task, [tmp_path / "episode_000000.h5"])
    info, demos = read_demos(path)
    assert read_info(path).instruction == scene.task.instruction
    expected = official_demo(episode)
    np.testing.assert_array_equal(demos[0].states, rollout.states[:-1])
    np.testing.assert_array_equal(demos[0].actions, rollout.actions.astype(np.float64))
    np.testing.assert_allclose(demos[0].obs["ee_pos"], expected.obs["ee_pos"])
    np.testing.assert_allclose(demos[0].robot_states[:, :2], episode.frames["qpos"][:-1, 7:9])

    imported = import_libero_file(path, ENV, tmp_path / "imported", mesh_points_per_link=16, progress=False)
    back = read_episode(imported[0])
    np.testing.assert_array_equal(back.frames["rgb"][:-1], episode.frames["rgb"][:-1])
    np.testing.assert_allclose(back.frames["link_poses"][:-1], episode.frames["link_poses"][:-1], atol=1e-5)
    np.testing.assert_array_equal(back.actions, episode.actions)  # (the last frame is simulated again)
    with pytest.raises(RoboFlow4DError, match="pass the matching --env"):
        import_libero_file(path, "libero_object/1", tmp_path / "wrong", progress=False)


def test_flows_are_made_from_libero_episodes_like_any_other(scene, rollout, tmp_path):
    from roboflow4d.config import CollectConfig, FlowConfig
    from roboflow4d.data.collect_libero import _episode
    from roboflow4d.data.episodes import write_episode
    from roboflow4d.data.flows import make_flows

    episode = _episode(scene, CollectConfig(env_id=ENV), 0, rollout.actions, rollout.states, rollout.success,
                       scene.gripper_mesh_points(64, seed=0))
    write_episode(tmp_path / "demos" / "episode_000000.h5", episode)
    report = make_flows([tmp_path / "demos"], tmp_path / "flows.h5", FlowConfig(num_points=16, num_keyframes=4),
                        progress=False)
    # every sample's query points come from the hand's segmentation in its own start frame
    assert report.samples > 0 and report.track_sources_per == "sample"
    assert report.track_sources == {"mask": report.samples}


def test_demos_collected_with_the_wrist_camera_feed_a_wrist_camera_policy(rollout, tmp_path):
    from roboflow4d.config import CollectConfig
    from roboflow4d.data.collect_libero import _episode
    from roboflow4d.data.episodes import read_episode, write_episode
    from roboflow4d.envs.libero import LiberoScene
    from roboflow4d.evaluate.closed_loop import make_loop_env
    from roboflow4d.policy.config import PolicyConfig
    from roboflow4d.policy.data import PolicyDataset

    wrist_scene = LiberoScene(ENV, wrist=True)
    try:
        config = CollectConfig(env_id=ENV, mesh_points_per_link=16, wrist=True)
        episode = _episode(wrist_scene, config, 0, rollout.actions, rollout.states, rollout.success,
                           wrist_scene.gripper_mesh_points(16, seed=0))
    finally:
        wrist_scene.close()
    write_episode(tmp_path / "wrist" / "episode_000000.h5", episode)
    back = read_episode(tmp_path / "wrist" / "episode_000000.h5")
    assert back.frames["wrist_rgb"].shape == back.frames["rgb"].shape
    assert np.abs(back.frames["wrist_rgb"].astype(int) - back.frames["rgb"]).mean() > 20  # another view
    policy = PolicyConfig(action_dim=7, image_size=32, wrist_camera=True)
    data = PolicyDataset(tmp_path / "wrist", "all", policy)
    assert data[3]["wrist_images"].shape == data[3]["images"].shape == (2, 3, 32, 32)
    del back.frames["wrist_rgb"]
    write_episode(tmp_path / "agentview" / "episode_000000.h5", back)
    assert "wrist_rgb" not in read_episode(tmp_path / "agentview" / "episode_000000.h5").frames
    with pytest.raises(RoboFlow4DError, match="has no wrist camera images: collect the demos with --wrist"):
        PolicyDataset(tmp_path / "agentview", "all", policy)
    with pytest.raises(RoboFlow4DError, match="the PushCube-v1 loop renders one camera"):
        make_loop_env("PushCube-v1", episodes=1, seed=0, planner=None, max_steps=10, wrist=True)


def test_a_scene_renders_its_own_view_after_another_scene_was_opened_and_closed(scene):
    from roboflow4d.envs.libero import LiberoScene

    scene.reset(0)
    before = scene.render()
    LiberoScene(ENV).close()
    after = scene.render()
    assert before["depth"].min() > 0 and before["depth"].max() < 5000  # mm, a table-top scene
    for key in ("rgb", "depth", "segmentation"):
        assert np.array_equal(after[key], before[key]), key


def test_loop_env_starts_episodes_from_initial_states_and_refuses_what_it_cannot_run(scene):
    from roboflow4d.evaluate.closed_loop import default_max_steps, default_seed, make_loop_env

    assert default_seed(ENV) == 0 and default_max_steps(ENV) == 280 and default_max_steps("PushCube-v1") == 100
    with pytest.raises(RoboFlow4DError, match="initial states 0..49"):
        make_loop_env(ENV, episodes=10, seed=45, planner=None, max_steps=280)
    with pytest.raises(RoboFlow4DError, match="on LIBERO use a RoboFlow4D model"):
        make_loop_env(ENV, episodes=1, seed=0, planner="oracle", max_steps=280)


def test_a_libero_demo_goes_out_as_lerobot_and_in_as_a_release_tracks_file(scene, rollout, tmp_path):
    import h5py

    from roboflow4d.config import CollectConfig, FilterConfig, TrackConfig
    from roboflow4d.data.collect_libero import _episode
    from roboflow4d.data.episodes import episode_files, read_episode, write_episode
    from roboflow4d.data.export_lerobot import export_lerobot
    from roboflow4d.data.import_tracks import episodes_from_tracks_file
    from roboflow4d.data.lerobot import LeRobotDataset
    from roboflow4d.data.tracks import gripper_tracks

    episode = _episode(scene, CollectConfig(env_id=ENV), 0, rollout.actions, rollout.states, rollout.success,
                       scene.gripper_mesh_points(64, seed=0))
    write_episode(tmp_path / "demos" / "episode_000000.h5", episode)
    episode = read_episode(episode_files(tmp_path / "demos")[0])
    back = LeRobotDataset(export_lerobot(tmp_path / "demos", tmp_path / "lerobot", progress=False)).episode(0)
    np.testing.assert_array_equal(back.features["action"], episode.actions)
    assert back.tasks == [scene.task.instruction] and back.length == episode.num_steps
    tracks = gripper_tracks(episode, 16, TrackConfig(), FilterConfig())
    with h5py.File(tmp_path / "libero_tracks.hdf5", "w") as f:  # the release's layout
        f.attrs.update(task_text=scene.task.instruction, image_key="agentview_rgb")
        g = f.create_group("data/demo_0")
        g.attrs.update(prompt=scene.task.instruction, has_tracks=True, point_traj_units="m",
                       point_traj_coordinate_frame="world")
        g["frames_rgb"] = np.moveaxis(episode.frames["rgb"], -1, 1)
        g["intrs"], g["extr"] = episode.frames["intrinsic"], episode.frames["extrinsic"]
        g["point_traj_metric"], g["actions"] = tracks.points, episode.actions
    [imported] = episodes_from_tracks_file(tmp_path / "libero_tracks.hdf5", gripper_sign=-1.0)
    again = gripper_tracks(imported, 16, TrackConfig(), FilterConfig())
    distance = np.linalg.norm(again.points[:, :, None] - tracks.points[:, None], axis=-1).min(-1)
    assert np.median(distance) < 0.005
    assert imported.gripper_command.tolist() == episode.gripper_command.tolist()


def test_a_libero_demo_as_lerobot_and_as_a_recording_folder_imports_back_by_forward_kinematics(scene, tmp_path):
    # (before the test that opens a scene of its own, as above.) LIBERO's Panda is an MJCF; robosuite ships a
    # URDF of the same arm, whose base frame sits 0.333 m above the MJCF's link 0 (and 0.1 m aside) and whose
    # hand is turned about its axis against LIBERO's gripper body: each link's fixed mount is read from the
    # first frame, and every later frame is forward kinematics alone
    import json
    from pathlib import Path

    import robosuite

    from roboflow4d.cli import main
    from roboflow4d.config import CollectConfig, FilterConfig, TrackConfig
    from roboflow4d.data.collect_libero import _episode
    from roboflow4d.data.episodes import episode_files, read_episode, write_episode
    from roboflow4d.data.export_lerobot import export_lerobot
    from roboflow4d.data.robot import RobotModel
    from roboflow4d.data.tracks import gripper_tracks, track_points
    from roboflow4d.envs.libero_expert import run_expert
    from roboflow4d.geometry import invert_pose, transform

    urdf = Path(robosuite.__file__).parent / "models/assets/bullet_data/panda_description/urdf/panda_arm_hand.urdf"
    links = ["panda_hand", "panda_leftfinger", "panda_rightfinger"]  # LIBERO's GRIPPER_LINKS, in order
    scene.reset_random(1)
    rollout = run_expert(scene, max_steps=40)
    episode = _episode(scene, CollectConfig(env_id=ENV), 1, rollout.actions, rollout.states, rollout.success,
                       scene.gripper_mesh_points(64, seed=0))
    write_episode(tmp_path / "demos" / "episode_000000.h5", episode)
    episode = read_episode(episode_files(tmp_path / "demos")[0])
    # the URDF's base in LIBERO's world, from link 3 (a frame both models share) at the episode's end
    data, model = scene.sim.data, scene.sim.model
    body = model.body_name2id("robot0_link3")
    link3 = np.eye(4)
    link3[:3, :3], link3[:3, 3] = data.body_xmat[body].reshape(3, 3), data.body_xpos[body]
    fk3 = RobotModel(urdf, ["panda_link3"], "panda_hand").link_poses(scene.proprio()["qpos"][None, :8])[0, 0]
    base = link3 @ invert_pose(fk3)
    extrinsic = np.vstack([episode.frames["extrinsic"][0], [0, 0, 0, 1]]) @ base  # base -> camera
    (tmp_path / "calibration.json").write_text(json.dumps({"intrinsic": episode.frames["intrinsic"][0].tolist(),
                                                           "extrinsic": extrinsic[:3].tolist()}))
    export_lerobot(tmp_path / "demos", tmp_path / "lerobot", progress=False)
    assert main(["import", "--format", "lerobot", "--recordings", str(tmp_path / "lerobot"), "--urdf", str(urdf),
                 "--gripper-links", *links, "--tcp-link", "panda_hand", "--joint-columns", "0:8",
                 "--gripper-open", "negative", "--calibration", str(tmp_path / "calibration.json"),
                 "--out", str(tmp_path / "in")]) == 0
    imported = read_episode(episode_files(tmp_path / "in")[0])
    t = episode.num_steps  # a LeRobot row per executed step
    tracks = gripper_tracks(episode, 32, TrackConfig(), FilterConfig())
    mount = invert_pose(imported.frames["link_poses"][0, :3]) @ invert_pose(base) @ episode.frames["link_poses"][0, :3]
    local = transform_each(tracks.local, mount[tracks.link_index])  # the points in the URDF's link frames
    ours = track_points(imported, tracks.link_index, local)[1:]
    exact = transform(tracks.points[1:t], invert_pose(base))
    error = np.linalg.norm(ours - exact, axis=-1)[tracks.visibility[1:t] > 0]
    travel = np.linalg.norm(episode.frames["tcp_pose"][t - 1, :3] - episode.frames["tcp_pose"][0, :3])
    assert travel > 0.1 and np.median(error) < 0.005, (travel, np.median(error))
    assert imported.gripper_command.tolist() == episode.gripper_command[: t - 1].tolist()
    assert imported.instruction == scene.task.instruction
    # the same demo as a plain recording folder: a 4:3 crop of the camera, depth in mm, joints by name (the
    # URDF's second finger joint mimics the first, so LIBERO's own value for it is not read)
    from recordings import write_recording

    write_recording(episode, tmp_path / "rec" / "demo0", base)
    joints = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]
    assert main(["import", "--format", "folder", "--recordings", str(tmp_path / "rec"), "--urdf", str(urdf),
                 "--gripper-links", *links, "--tcp-link", "panda_hand", "--joint-names", *joints,
                 "--gripper-open", "negative", "--out", str(tmp_path / "folder")]) == 0
    recorded = read_episode(episode_files(tmp_path / "folder")[0])
    assert recorded.frames["rgb"].shape[1:3] == (96, 128)
    ours = track_points(recorded, tracks.link_index, local)[1:]
    exact = transform(tracks.points[1:], invert_pose(base))
    error = np.linalg.norm(ours - exact, axis=-1)[tracks.visibility[1:] > 0]
    assert np.median(error) < 0.005, np.median(error)


def test_the_expert_holds_a_bowl_by_its_rim_and_sets_it_on_the_plate():
    from roboflow4d.envs.libero import LiberoScene
    from roboflow4d.envs.libero_expert import MAX_GRASP_WIDTH, TaskExpert, run_expert

    scene = LiberoScene("libero_spatial/0")  # "pick up the black bowl between the plate and the ramekin ..."
    try:
        scene.reset_random(0)
        expert = TaskExpert(scene)
        bowl = expert._points(expert.steps[0].subject)
        grasp, _ = expert._grasp_plan(expert.steps[0].subject, bowl)
        centre = (bowl[:, :2].max(0) + bowl[:, :2].min(0)) / 2
        assert np.ptp(bowl[:, 0]) > MAX_GRASP_WIDTH  # too wide for the fingers: a rim grasp
        assert np.linalg.norm(grasp[:2] - centre) > 0.03  # at the rim, not the centre
        result = run_expert(scene, max_steps=scene.task.max_steps)
        assert result.succeeded
    finally:
        scene.close()


def test_eval_suite_stopped_by_sigterm_resumes_to_the_episodes_of_an_uninterrupted_run(scene, rollout, tmp_path):
    """A real ``roboflow4d eval-suite`` process (a tiny policy trained on the expert's rollout, one task x two
    initial states), stopped once its first episode is recorded; re-run, it runs only the other one. Episodes
    compare whole but for their wall-clock timings."""
    import json
    import signal

    from stopping import run_cli, stop_when
    from tiny import TINY_POLICY

    from roboflow4d.config import CollectConfig
    from roboflow4d.data.collect_libero import _episode
    from roboflow4d.data.episodes import write_episode
    from roboflow4d.policy.train import train_policy
    from roboflow4d.training import TrainConfig

    episode = _episode(scene, CollectConfig(env_id=ENV, mesh_points_per_link=16), 0, rollout.actions,
                       rollout.states, rollout.success, scene.gripper_mesh_points(16, seed=0))
    for name in ("episode_000000.h5", "episode_000001.h5"):  # one of them the validation episode
        write_episode(tmp_path / "demos" / name, episode)
    policy = train_policy(tmp_path / "demos", tmp_path / "policy", TINY_POLICY.replace(state_dim=16),
                          TrainConfig(steps=2, batch_size=4, warmup=1, save_every=2, eval_every=2, log_every=1),
                          progress=False)
    args = ["eval-suite", "--suite", "libero_object", "--tasks", "0", "--episodes", "2", "--max-steps", "8",
            "--policy", str(policy.parent)]

    def run(out):
        run_cli([*args, "--out", str(out)])
        return json.loads((out / "suite.json").read_text()), json.loads((out / "task_0.json").read_text())["episodes"]

    straight_suite, straight = run(tmp_path / "straight")
    stopped = tmp_path / "stopped"
    code, err = stop_when([*args, "--out", str(stopped)], (stopped / "task_0.json").is_file)
    kept = json.loads((stopped / "task_0.json").read_text())["episodes"]
    said = f"exit {code}, {len(kept)} episodes kept; stderr: {err[-1500:]}"
    assert code == 128 + signal.SIGTERM and len(kept) == 1, said
    assert not (stopped / "suite.json").exists()  # the suite's record waits for its last task
    resumed_suite, resumed = run(stopped)
    assert resumed[0] == kept[0]  # taken over, not run again
    timing = {"seconds", "seconds_to_success", "planner_latency", "policy_latency"}
    assert [{k: v for k, v in e.items() if k not in timing} for e in resumed] == \
        [{k: v for k, v in e.items() if k not in timing} for e in straight]
    assert [e["seed"] for e in resumed] == [0, 1]
    for record in (straight_suite, resumed_suite):
        assert record["episodes"] == 2 and record["tasks"][0]["success_by_state"].keys() == {"0", "1"}
    assert resumed_suite["tasks"][0]["success_by_state"] == straight_suite["tasks"][0]["success_by_state"]
