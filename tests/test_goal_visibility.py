"""scripts/goal_visibility.py on a real PickCube demo: the goal's id, and its visible fraction per sample."""

from pathlib import Path

import h5py
import numpy as np
import pytest
from script_loader import load_script

from roboflow4d.config import FlowConfig
from roboflow4d.data.dataset import FlowDataset
from roboflow4d.data.flows import make_flows


def _script():
    return load_script("goal_visibility")


@pytest.mark.sim
def test_the_goal_is_the_green_sphere_and_its_fractions_are_of_the_episodes_most(pick_demos, tmp_path):
    script = _script()
    goal_id = script.goal_segmentation_id("PickCube-v1")
    demo = sorted(Path(pick_demos).glob("*.h5"))[0]
    counts = script.goal_pixels(demo, goal_id)
    with h5py.File(demo) as f:
        t = int(np.argmax(counts))
        rgb, seg = f["obs/rgb"][t].astype(int), f["obs/segmentation"][t]
    sphere = rgb[seg == goal_id]
    assert counts.max() > 5 and (sphere[:, 1] > sphere[:, 0] + 40).all() and (sphere[:, 1] > sphere[:, 2] + 40).all()
    flows = tmp_path / "pick.h5"
    make_flows([pick_demos], flows, FlowConfig(val_fraction=0.0), progress=False)
    at_start, at_best = script.visible_fractions(FlowDataset(flows, "train"), [str(pick_demos)], goal_id)
    with h5py.File(flows) as f:
        start = f["start_t"][()]
    np.testing.assert_allclose(at_start, counts[start] / counts.max())
    assert (at_best >= at_start).all() and at_best.max() <= 1.0


@pytest.mark.sim
def test_the_reader_report_groups_samples_by_where_the_goal_marker_shows(pick_demos, tmp_path):
    script, report = _script(), load_script("goal_reader_report")
    goal_id = script.goal_segmentation_id("PickCube-v1")
    demo = sorted(Path(pick_demos).glob("*.h5"))[0]
    counts = script.goal_pixels(demo, goal_id)
    flows = tmp_path / "pick.h5"
    make_flows([pick_demos], flows, FlowConfig(val_fraction=0.0, first_frame=True), progress=False)
    dataset = FlowDataset(flows, "train")
    chosen = np.arange(len(dataset))
    shown = report.marker_shown(dataset, chosen, [str(pick_demos)], "PickCube-v1")
    with h5py.File(flows) as f:
        start, oldest = f["start_t"][()], f["history_t"][()][:, 0]
    assert (oldest == 0).all()  # the episode's first frame
    expected = np.where(counts[oldest] > 0, "oldest", np.where(counts[start] > 0, "start", "neither"))
    np.testing.assert_array_equal(shown, expected)
    assert set(shown) <= {"oldest", "start", "neither"}
