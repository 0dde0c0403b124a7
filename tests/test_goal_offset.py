"""scripts/goal_offset.py on real PickCube demos: each goal's offset from the TCP, and its spread."""

import h5py
import numpy as np
import pytest
from script_loader import load_script

from roboflow4d.config import FlowConfig
from roboflow4d.data.dataset import FlowDataset
from roboflow4d.data.flows import make_flows


@pytest.mark.sim
def test_the_goal_sits_above_the_tcp_with_little_spread(pick_demos, tmp_path):
    script = load_script("goal_offset")
    flows = tmp_path / "pick.h5"
    make_flows([pick_demos], flows, FlowConfig(val_fraction=0.0), progress=False)
    dataset = FlowDataset(flows, "train")
    offsets, segments = script.goal_offsets(dataset, [str(pick_demos)])
    with h5py.File(flows) as f:
        name = f["episode_names"][()][f["episode"][0]].decode().split("/")[1]
        first = f["flow"][0][:, -1].mean(0), int(f["keyframe_t"][0, -1])
    with h5py.File(pick_demos / f"{name}.h5") as f:
        tcp = f["proprio/tcp_pose"][first[1], :3]
    np.testing.assert_allclose(offsets[0], first[0] - tcp, atol=1e-6)
    rows = script.summary(offsets, segments)
    assert [r["samples"] for r in rows] == ["all", "segment 0", "segment 1"]
    assert rows[0]["count"] == len(dataset) == rows[1]["count"] + rows[2]["count"]
    # the gripper's points lie above the TCP (the hand over the fingertips), whatever the gripper's yaw
    assert all(0.03 < r["mean_offset_m"][2] < 0.12 and r["spread_m"] < 0.03 for r in rows)
