"""scripts/goal_reading.py on a real PickCube demo: the goal sphere's centre from its pixels and depth."""

from pathlib import Path

import h5py
import numpy as np
import pytest
from script_loader import load_script

from roboflow4d.data.geometry import project
from roboflow4d.envs.maniskill import make_env


@pytest.mark.sim
def test_the_spheres_centre_from_its_pixels_and_depth_is_the_tasks_goal(pick_demos):
    script = load_script("goal_reading")
    goal_id = load_script("goal_visibility").goal_segmentation_id("PickCube-v1")
    radius = script.goal_radius("PickCube-v1")
    assert radius == pytest.approx(0.025)
    env = make_env("PickCube-v1", render=False)
    try:
        for demo in sorted(Path(pick_demos).glob("*.h5"))[:2]:
            with h5py.File(demo) as f:
                seed = int(f.attrs["seed"])
                intrinsic, extrinsic = f["camera/intrinsic"][0], f["camera/extrinsic"][0]
            sphere = script.sphere_in_view(demo, goal_id, radius)
            env.reset(seed=seed)
            goal = np.asarray(env.unwrapped.goal_site.pose.p, dtype=np.float64).reshape(3)
            # the surface's mean alone would sit 2/3 of a radius (1.7 cm) nearer the camera
            assert np.linalg.norm(sphere["centre"] - goal) < 0.004
            uv, _ = project(goal[None].astype(np.float32), intrinsic, extrinsic)
            assert np.linalg.norm(sphere["uv"] - uv[0]) < 0.6  # pixels
            assert sphere["counts"].max() > 5
    finally:
        env.close()
