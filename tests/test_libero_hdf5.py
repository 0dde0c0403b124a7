"""The official LIBERO demonstration schema: reading a file laid out as the benchmark writes it, round trips,
and clear errors for files that are not in the schema."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from roboflow4d.data.libero_hdf5 import LiberoDemo, LiberoFileInfo, read_demos, read_info, write_demos
from roboflow4d.errors import RoboFlow4DError

INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def _official_file(path, num_demos=11, steps=6, seed=0):
    """Laid out as LIBERO's dataset script lays out its files (written here with h5py directly, so that the
    reader is checked against the schema rather than against our own writer)."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                 "domain_name": "robosuite", "language_instruction": INSTRUCTION})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = "libero_spatial/task.bddl"
        data.attrs["bddl_file_content"] = "(define (problem x))"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                             "env_kwargs": {"control_freq": 20}})
        for i in range(num_demos):
            g = data.create_group(f"demo_{i}")
            obs = g.create_group("obs")
            ee = rng.normal(size=(steps, 6))
            obs["gripper_states"] = rng.normal(size=(steps, 2))
            obs["joint_states"] = rng.normal(size=(steps, 7))
            obs["ee_states"] = ee
            obs["ee_pos"] = ee[:, :3]
            obs["ee_ori"] = ee[:, 3:]
            image = np.zeros((steps, 8, 8, 3), np.uint8)
            image[:, 0] = i + 1  # the first stored row: the bottom of the upright image (opengl convention)
            obs["agentview_rgb"] = image
            obs["eye_in_hand_rgb"] = image + 100
            g["actions"] = np.full((steps, 7), float(i))
            g["states"] = rng.normal(size=(steps, 47))
            g["robot_states"] = rng.normal(size=(steps, 9))
            done = np.zeros(steps, np.uint8)
            done[-1] = 1
            g["rewards"], g["dones"] = done, done
            g.attrs["num_samples"] = steps
            g.attrs["model_file"] = f"<mujoco model='{i}'/>"
            g.attrs["init_state"] = g["states"][0]
        data.attrs["num_demos"] = num_demos
        data.attrs["total"] = num_demos * steps


def test_reader_follows_the_official_layout(tmp_path):
    _official_file(tmp_path / "task_demo.hdf5")
    info, demos = read_demos(tmp_path / "task_demo.hdf5")
    assert info.instruction == INSTRUCTION and info.env_name == "Libero_Tabletop_Manipulation"
    assert info.env_args["env_kwargs"]["control_freq"] == 20 and info.image_convention == "opengl"
    assert len(demos) == 11
    assert [d.actions[0, 0] for d in demos] == list(range(11))  # demo_10 comes after demo_9, not after demo_1
    d = demos[3]
    assert len(d) == 6 and d.states.shape == (6, 47) and d.robot_states.shape == (6, 9)
    assert d.obs["agentview_rgb"].shape == (6, 8, 8, 3) and d.model_file == "<mujoco model='3'/>"
    np.testing.assert_array_equal(d.obs["ee_pos"], d.obs["ee_states"][:, :3])
    upright = d.image("agentview_rgb", info.image_convention)
    assert (upright[:, -1] == 4).all() and (upright[:, 0] == 0).all()  # flipped: stored row 0 is the bottom
    _, light = read_demos(tmp_path / "task_demo.hdf5", images=False)
    assert "agentview_rgb" not in light[0].obs and "joint_states" in light[0].obs


def test_written_files_round_trip_and_read_like_official_ones(tmp_path):
    _official_file(tmp_path / "official.hdf5", num_demos=3)
    info, demos = read_demos(tmp_path / "official.hdf5")
    write_demos(tmp_path / "ours.hdf5", info, demos)
    info2, demos2 = read_demos(tmp_path / "ours.hdf5")
    assert info2 == info
    for a, b in zip(demos, demos2, strict=True):
        for key in ("actions", "states", "robot_states", "rewards", "dones"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert a.obs.keys() == b.obs.keys() and a.model_file == b.model_file
        for key in a.obs:
            np.testing.assert_array_equal(a.obs[key], b.obs[key])
    with h5py.File(tmp_path / "ours.hdf5") as f:  # the bookkeeping attributes the benchmark's loaders read
        assert f["data"].attrs["num_demos"] == 3 and f["data"].attrs["total"] == 18
        assert f["data/demo_2"].attrs["num_samples"] == 6
        np.testing.assert_array_equal(f["data/demo_2"].attrs["init_state"], demos[2].states[0])
    assert not list(tmp_path.glob("*.tmp"))


def test_minimal_demo_gets_rewards_and_dones_at_the_last_step(tmp_path):
    demo = LiberoDemo(actions=np.zeros((4, 7)), states=np.zeros((4, 10)), obs={})
    write_demos(tmp_path / "d.hdf5", LiberoFileInfo("env", {"language_instruction": "open the drawer"}), [demo])
    info, (back,) = read_demos(tmp_path / "d.hdf5")
    assert info.instruction == "open the drawer"
    assert back.dones.tolist() == [0, 0, 0, 1] and back.rewards.tolist() == [0, 0, 0, 1]


def test_files_outside_the_schema_are_refused_with_the_reason(tmp_path):
    with pytest.raises(RoboFlow4DError, match="no such LIBERO demonstration file"):
        read_demos(tmp_path / "missing.hdf5")
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f["x"] = 1
    with pytest.raises(RoboFlow4DError, match="has no 'data' group"):
        read_info(tmp_path / "empty.hdf5")
    _official_file(tmp_path / "broken.hdf5", num_demos=2)
    with h5py.File(tmp_path / "broken.hdf5", "a") as f:
        del f["data/demo_1/states"]
        del f["data/demo_0/obs/joint_states"]
        f["data/demo_0/obs/joint_states"] = np.zeros((5, 7))
    with pytest.raises(RoboFlow4DError, match="demo_0/obs/joint_states has 5 steps, actions have 6"):
        read_demos(tmp_path / "broken.hdf5")
    with h5py.File(tmp_path / "broken.hdf5", "a") as f:
        del f["data/demo_0"]
    with pytest.raises(RoboFlow4DError, match="demo_1 lacks states"):
        read_demos(tmp_path / "broken.hdf5")
