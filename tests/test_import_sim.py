"""Recordings without a simulator -> episodes: a ManiSkill demo written out as a plain recording folder (a 4:3
crop of its camera, depth in millimetres, the calibration in the robot's base frame, joint states) and imported
back gives the simulator's gripper tracks by forward kinematics of the Panda's URDF."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from recordings import write_recording

from roboflow4d.config import FilterConfig, TrackConfig
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.importing import ImportSettings, align, import_folders, read_folder
from roboflow4d.data.robot import RobotModel
from roboflow4d.data.tracks import gripper_tracks, track_points
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import invert_pose, transform

JOINTS = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]


def _panda(links) -> RobotModel:
    import mani_skill

    urdf = Path(mani_skill.__file__).parent / "assets/robots/panda/panda_v2.urdf"
    return RobotModel(urdf, list(links), "panda_hand_tcp", JOINTS)


def _base_in_world(episode, robot) -> np.ndarray:
    """The robot base's world pose: the simulator's link pose times the inverse of its base-frame pose."""
    fk = robot.link_poses(episode.frames["qpos"][:1])[0, 0]
    return episode.frames["link_poses"][0, 0] @ invert_pose(fk)


@pytest.mark.sim
def test_a_recorded_demo_imported_by_forward_kinematics_has_the_simulators_tracks(push_demos, tmp_path):
    from roboflow4d.cli import main
    from roboflow4d.config import FlowConfig
    from roboflow4d.data.flows import make_flows

    original = read_episode(episode_files(push_demos)[0])
    robot = _panda(original.links)
    base = _base_in_world(original, robot)
    write_recording(original, tmp_path / "rec" / "demo0", base)
    write_recording(read_episode(episode_files(push_demos)[1]), tmp_path / "rec" / "demo1", base)
    urdf = robot.path
    code = main(["import", "--format", "folder", "--recordings", str(tmp_path / "rec"), "--urdf", str(urdf),
                 "--gripper-links", *original.links, "--tcp-link", "panda_hand_tcp", "--joint-names", *JOINTS,
                 "--out", str(tmp_path / "imported")])
    assert code == 0
    imported = read_episode(episode_files(tmp_path / "imported")[0])
    assert imported.frames["rgb"].shape[1:3] == (96, 128)  # the 4:3 camera kept
    # the simulator's exact tracks, in the base frame, against the same link points moved by FK
    tracks = gripper_tracks(original, 32, TrackConfig(), FilterConfig())
    exact = transform(tracks.points, invert_pose(base))
    ours = track_points(imported, tracks.link_index, tracks.local)
    error = np.linalg.norm(ours - exact, axis=-1)[tracks.visibility > 0]
    assert np.median(error) < 0.005 and error.max() < 0.01, (np.median(error), error.max())
    # its own tracks (mesh points, visibility from depth) are seen where the simulator's are
    own = gripper_tracks(imported, 32, TrackConfig(), FilterConfig())
    assert own.source == "mesh" and 0.2 < own.visibility.mean() <= 1.0
    np.testing.assert_allclose(imported.frames["tcp_pose"][:, :3],
                               transform(original.frames["tcp_pose"][:, :3], invert_pose(base)), atol=1e-4)
    assert imported.gripper_command.tolist() == original.gripper_command.tolist()
    # make-flows runs unchanged and cuts the same atomic segments
    flows = [tmp_path / "a.h5", tmp_path / "b.h5"]
    for demos, out in ((push_demos, flows[0]), (tmp_path / "imported", flows[1])):
        make_flows([demos], out, FlowConfig(val_fraction=0.0), progress=False)
    import h5py

    with h5py.File(flows[0]) as a, h5py.File(flows[1]) as b:
        first, ours_first = a["episode"][()] == 0, b["episode"][()] == 0
        assert a["start_t"][first].tolist() == b["start_t"][ours_first].tolist()
        assert a["keyframe_t"][first].tolist() == b["keyframe_t"][ours_first].tolist()
    # and the world model and a policy train on them unchanged
    from tiny import TINY, TINY_POLICY

    from roboflow4d.model.train import train_flow
    from roboflow4d.policy.train import train_policy
    from roboflow4d.training import TrainConfig

    split = tmp_path / "c.h5"  # one episode trains, one validates
    make_flows([tmp_path / "imported"], split, FlowConfig(val_fraction=0.5), progress=False)
    steps = TrainConfig(steps=2, batch_size=2, warmup=1, save_every=2, eval_every=2, log_every=1)
    assert (train_flow(split, tmp_path / "world", TINY, steps, progress=False) / "model.safetensors").is_file()
    config = TINY_POLICY.replace(action_dim=imported.actions.shape[1], state_dim=9 + 7)
    policy = train_policy(tmp_path / "imported", tmp_path / "policy", config, steps, flow="oracle", flows=split,
                          progress=False)
    assert (policy / "policy.safetensors").is_file()


def test_states_and_frames_are_aligned_by_time():
    times = np.array([0.0, 0.1, 0.2, 0.3])
    values = np.array([[0.0], [1.0], [2.0], [3.0]])
    at = np.array([0.05, 0.2, 0.29])
    np.testing.assert_allclose(align(values, times, at, interpolate=True)[:, 0], [0.5, 2.0, 2.9])
    np.testing.assert_array_equal(align(values, times, at, interpolate=False)[:, 0], [0.0, 2.0, 2.0])


def _minimal(folder: Path, frames=3, states=3):
    (folder / "rgb").mkdir(parents=True)
    for t in range(frames):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(folder / "rgb" / f"{t:06d}.png")
    (folder / "instruction.txt").write_text("push")
    (folder / "calibration.json").write_text(json.dumps({"intrinsic": np.eye(3).tolist(),
                                                         "extrinsic": np.eye(4)[:3].tolist()}))
    np.save(folder / "joints.npy", np.zeros((states, 9)))
    np.save(folder / "gripper.npy", np.ones(states))


def test_a_recording_with_missing_or_mismatched_pieces_names_the_fix_and_leaves_nothing(tmp_path):
    _minimal(tmp_path / "a", frames=3, states=4)
    with pytest.raises(RoboFlow4DError, match="3 frames and 4 joint states, and no frame_times.npy"):
        read_folder(tmp_path / "a", 20)
    _minimal(tmp_path / "b")
    (tmp_path / "b" / "calibration.json").unlink()
    with pytest.raises(RoboFlow4DError, match="calibration.json is missing; a recording folder holds"):
        read_folder(tmp_path / "b", 20)
    robot = _panda(["panda_hand"])
    _minimal(tmp_path / "c")
    _minimal(tmp_path / "d", frames=3, states=2)
    np.save(tmp_path / "d" / "state_times.npy", np.array([0.0, 0.05]))
    with pytest.raises(RoboFlow4DError, match="the states \\(0-0.05 s\\) do not cover the frames \\(0-0.1 s\\)"):
        import_folders([tmp_path / "c", tmp_path / "d"], tmp_path / "out", robot, ImportSettings(), progress=False)
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()
    with pytest.raises(RoboFlow4DError, match="has no link 'gripper'; its links are"):
        _panda(["gripper"])
    with pytest.raises(RoboFlow4DError, match="the recorded joints lack panda_joint7"):
        RobotModel(robot.path, ["panda_hand"], "panda_hand_tcp", JOINTS[:6])


def test_meshes_named_by_ros_package_urls_are_found_in_the_package_above_the_urdf(tmp_path):
    package = tmp_path / "arm_description"
    (package / "urdf").mkdir(parents=True)
    (package / "meshes").mkdir()
    urdf = package / "urdf" / "arm.urdf"
    urdf.write_text('<robot name="arm"><link name="base"/><link name="hand"><visual><geometry>'
                    '<mesh filename="package://arm_description/meshes/hand.stl"/></geometry></visual></link>'
                    '<joint name="j" type="revolute"><parent link="base"/><child link="hand"/><axis xyz="0 0 1"/>'
                    '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>')
    robot = RobotModel(urdf, ["hand"], "hand")
    assert robot.mesh_path("package://arm_description/meshes/hand.stl") == package / "meshes" / "hand.stl"
    assert robot.mesh_path("../meshes/hand.stl") == package / "meshes" / "hand.stl"
    with pytest.raises(RoboFlow4DError, match="the mesh package://arm_description/meshes/hand.stl of link 'hand' is "
                                              "not at .*arm_description/meshes/hand.stl"):
        robot.mesh_points(4, np.random.default_rng(0))
    (package / "meshes" / "hand.stl").write_text("not a mesh")
    with pytest.raises(RoboFlow4DError, match="cannot read the mesh .*hand.stl of link 'hand'"):
        robot.mesh_points(4, np.random.default_rng(0))


@pytest.mark.sim
def test_a_lerobot_dataset_imports_back_to_the_simulators_tracks(push_demos, tmp_path):
    from roboflow4d.cli import main
    from roboflow4d.data.export_lerobot import export_lerobot

    export_lerobot(push_demos, tmp_path / "lerobot", progress=False)
    original = read_episode(episode_files(push_demos)[1])
    robot = _panda(original.links)
    base = _base_in_world(original, robot)
    extrinsic = np.vstack([original.frames["extrinsic"][0], [0, 0, 0, 1]]) @ base
    (tmp_path / "calibration.json").write_text(json.dumps({"intrinsic": original.frames["intrinsic"][0].tolist(),
                                                           "extrinsic": extrinsic[:3].tolist()}))
    common = ["import", "--format", "lerobot", "--recordings", str(tmp_path / "lerobot"), "--urdf", str(robot.path),
              "--gripper-links", *original.links, "--tcp-link", "panda_hand_tcp", "--joint-names", *JOINTS,
              "--joint-columns", "0:9"]
    assert main([*common, "--camera", "observation.images.nowhere", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
    assert main([*common, "--calibration", str(tmp_path / "calibration.json"), "--out", str(tmp_path / "in")]) == 0
    imported = read_episode(episode_files(tmp_path / "in")[1])
    t = original.num_steps  # a LeRobot row per executed step: the last observation is not exported
    tracks = gripper_tracks(original, 32, TrackConfig(), FilterConfig())
    exact = transform(tracks.points[:t], invert_pose(base))
    ours = track_points(imported, tracks.link_index, tracks.local)
    error = np.linalg.norm(ours - exact, axis=-1)[tracks.visibility[:t] > 0]
    assert np.median(error) < 0.005, np.median(error)
    assert imported.instruction == original.instruction and imported.frames["rgb"].shape[0] == t
    np.testing.assert_array_equal(imported.actions, original.actions[: t - 1])


def test_a_lerobot_dataset_without_calibration_says_how_to_give_one(tmp_path):
    from roboflow4d.data.import_lerobot import lerobot_recordings

    root = tmp_path / "d"
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "fps": 10, "data_path": "data/x.parquet",
        "features": {"observation.images.top": {"dtype": "video", "shape": [4, 4, 3]},
                     "observation.state": {"dtype": "float32", "shape": [9]},
                     "action": {"dtype": "float32", "shape": [8]}}}))
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"task_index": [0], "task": ["push"]}), root / "meta/tasks.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": [0], "length": [1], "dataset_from_index": [0], "dataset_to_index": [1],
                             **{f"videos/observation.images.top/{c}": [0] for c in ("chunk_index", "file_index")},
                             **{f"videos/observation.images.top/{c}_timestamp": [0.0] for c in ("from", "to")}}),
                   root / "meta/episodes/chunk-000/file-000.parquet")
    with pytest.raises(RoboFlow4DError, match="holds no camera calibration for observation.images.top"):
        lerobot_recordings(root)
    with pytest.raises(RoboFlow4DError, match="no feature 'observation.joints'; its features are"):
        lerobot_recordings(root, state_key="observation.joints")


def write_tracks_file(path: Path, episode, tracks, *, metric: bool, scale: float = 1.0) -> None:
    """The episode as the release's tracker writes it: frames (T, 3, H, W), the points in world frame (or,
    without ``metric``, in the tracker's scale: camera-frame points times ``scale``), intrinsics, extrinsics,
    depth in metres, actions."""
    import h5py

    t = episode.num_steps + 1
    with h5py.File(path, "w") as f:
        f.attrs.update(task_text=episode.instruction, image_key="agentview_rgb")
        g = f.create_group("data/demo_0")
        g.attrs.update(prompt=episode.instruction, has_tracks=True, point_traj_units="m" if metric else "tracker",
                       point_traj_coordinate_frame="world" if metric else "camera")
        g["frames_rgb"] = np.moveaxis(episode.frames["rgb"], -1, 1)
        g["intrs"] = episode.frames["intrinsic"]
        g["depth_metric"] = episode.depth_m
        g["actions"] = episode.actions
        g["robot_states"] = episode.frames["qpos"]
        if metric:
            g["extr"] = episode.frames["extrinsic"]
            g["point_traj_metric"] = tracks.points
            g["point_traj"] = tracks.points * 3.0  # the tracker's scale: ignored when the metric key is there
        else:  # camera-frame points of a static camera, in the tracker's own scale
            cam = transform(tracks.points, np.vstack([episode.frames["extrinsic"][0], [0, 0, 0, 1]]))
            g["point_traj"] = cam * scale
    assert len(tracks.points) == t


@pytest.mark.sim
@pytest.mark.parametrize("metric", [True, False])
def test_a_tracks_file_of_the_release_imports_with_its_own_tracks(push_demos, tmp_path, metric):
    from roboflow4d.cli import main

    original = read_episode(episode_files(push_demos)[0])
    tracks = gripper_tracks(original, 32, TrackConfig(), FilterConfig())
    write_tracks_file(tmp_path / "demo_tracks.hdf5", original, tracks, metric=metric, scale=0.37)
    assert main(["import", "--format", "tracks", "--recordings", str(tmp_path / "demo_tracks.hdf5"),
                 "--out", str(tmp_path / "in")]) == 0
    imported = read_episode(episode_files(tmp_path / "in")[0])
    back = gripper_tracks(imported, 32, TrackConfig(), FilterConfig())
    if metric:  # the same world frame: the very points
        expected = tracks.points
    else:  # the first camera is the world: the points in the camera frame, in metres
        expected = transform(tracks.points, np.vstack([original.frames["extrinsic"][0], [0, 0, 0, 1]]))
    # the same set of points, whatever order make-flows' spreading picks them in
    distance = np.linalg.norm(back.points[:, :, None] - expected[:, None], axis=-1).min(-1)
    assert np.median(distance) < 0.005, np.median(distance)
    assert imported.gripper_command.tolist() == original.gripper_command.tolist()
    np.testing.assert_array_equal(imported.frames["rgb"], original.frames["rgb"])
    if metric:  # and the same flow samples: cut at the same frames, each of its points moving as one of ours
        import h5py

        from roboflow4d.config import FlowConfig
        from roboflow4d.data.flows import make_flows

        # the file carries the points chosen in the first frame: the original's flows are made of those too
        config = FlowConfig(val_fraction=0.0, tracks=TrackConfig(query_frame="first"))
        for demos, out in ((push_demos, tmp_path / "a.h5"), (tmp_path / "in", tmp_path / "b.h5")):
            make_flows([demos], out, config, progress=False)
        with h5py.File(tmp_path / "a.h5") as a, h5py.File(tmp_path / "b.h5") as b:
            first = a["episode"][()] == 0
            assert a["keyframe_t"][first].tolist() == b["keyframe_t"][()].tolist()
            ours, theirs = a["flow"][()][first], b["flow"][()]  # (S, N, K, 3)
        apart = np.linalg.norm(theirs[:, :, None] - ours[:, None], axis=-1).max(-1).min(-1)  # (S, N)
        assert np.median(apart) < 0.005, np.median(apart)


def test_a_tracks_file_without_scale_or_camera_is_refused(tmp_path):
    import h5py

    from roboflow4d.data.import_tracks import episodes_from_tracks_file

    with h5py.File(tmp_path / "t.hdf5", "w") as f:
        g = f.create_group("data/demo_0")
        g["frames_rgb"] = np.zeros((3, 3, 8, 8), np.uint8)
        g["point_traj"] = np.ones((3, 4, 3))
        g["intrs"] = np.eye(3)
        g.attrs["point_traj_coordinate_frame"] = "camera"
    with pytest.raises(RoboFlow4DError, match="neither point_traj_metric nor depth to scale it by"):
        episodes_from_tracks_file(tmp_path / "t.hdf5")
    with h5py.File(tmp_path / "t.hdf5", "a") as f:
        del f["data/demo_0/intrs"]
    with pytest.raises(RoboFlow4DError, match="has no intrinsics"):
        episodes_from_tracks_file(tmp_path / "t.hdf5")


@pytest.mark.sim
def test_a_recording_without_joint_states_is_tracked_from_its_video(pick_demos, tmp_path):
    from roboflow4d.cli import main

    original = read_episode(episode_files(pick_demos)[0])
    folder = tmp_path / "rec" / "demo0"
    write_recording(original, folder, np.eye(4), crop=0)  # world frame = the simulator's
    (folder / "joints.npy").unlink()
    mask = np.isin(original.frames["segmentation"][0], original.link_seg_ids)
    Image.fromarray(mask.astype(np.uint8) * 255).save(folder / "mask.png")
    assert main(["import", "--recordings", str(folder), "--out", str(tmp_path / "in")]) == 0
    imported = read_episode(episode_files(tmp_path / "in")[0])
    assert json.loads(imported.config_json)["tracks"] == "video"
    # each tracked point against the simulator's track of the pixel it started on
    points = imported.frames["link_poses"][:, :-1, :3, 3]
    uv0 = points[0]
    from roboflow4d.geometry import project

    pix, _ = project(uv0[None], original.frames["intrinsic"][:1], original.frames["extrinsic"][:1])
    r, c = np.floor(pix[0, :, 1]).astype(int), np.floor(pix[0, :, 0]).astype(int)
    link_of = {int(s): i for i, s in enumerate(original.link_seg_ids)}
    links = np.array([link_of[int(s)] for s in original.frames["segmentation"][0, r, c]])
    from roboflow4d.geometry import transform_each

    local = transform_each(uv0, invert_pose(original.frames["link_poses"][0, links]))
    exact = track_points(original, links, local)
    tracked = np.median(np.linalg.norm(points - exact, axis=-1))
    still = np.median(np.linalg.norm(points[:1] - exact, axis=-1))
    assert tracked <= 0.5 * still, (tracked, still)  # at most half the error of leaving them where they start
    with pytest.raises(RoboFlow4DError, match="neither joints.npy .* nor mask.png"):
        (folder / "mask.png").unlink()
        read_folder(folder, 20)
