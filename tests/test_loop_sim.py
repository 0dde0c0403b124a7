"""The closed loop on the real PushCube-v1 env: query points, the eval harness, determinism, resumption."""

import json

import numpy as np
import pytest
from test_model import TINY as TINY_MODEL
from test_policy import TINY as TINY_POLICY

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
from roboflow4d.loop.config import LoopConfig
from roboflow4d.training import TrainConfig

pytestmark = pytest.mark.sim


def _train():
    return TrainConfig(steps=2, batch_size=4, warmup=1, save_every=2, eval_every=2, log_every=1)


@pytest.fixture(scope="module")
def trained(push_demos, push_flows, tmp_path_factory):
    from roboflow4d.model.train import train_flow
    from roboflow4d.policy.train import train_policy

    root = tmp_path_factory.mktemp("loop")
    world = train_flow(push_flows, root / "world", TINY_MODEL, _train(), progress=False)
    config = TINY_POLICY.replace(action_dim=8, state_dim=16)
    policy = train_policy(push_demos, root / "policy", config, _train(), flow="oracle", flows=push_flows,
                          progress=False)
    return world, policy


def test_query_points_for_the_planner_lie_on_the_gripper():
    from roboflow4d.loop.maniskill import ManiSkillLoopEnv, WorldModelPlanner

    env = ManiSkillLoopEnv("PushCube-v1", max_steps=5)
    try:
        obs = env.reset(3)

        class Config:
            history, num_points = 2, 16

        model = type("M", (), {"config": Config()})()
        planner = WorldModelPlanner(model, env.instruction, env.link_seg_ids)
        uv = planner.query_points(obs)
    finally:
        env.close()
    assert uv.shape == (16, 2)
    rows, cols = np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)
    assert np.isin(obs["segmentation"][rows, cols], env.link_seg_ids).all()
    assert len({(r, c) for r, c in zip(rows, cols, strict=True)}) == 16  # distinct pixels


def test_eval_runs_episodes_deterministically_and_resumes(trained, tmp_path):
    world, policy = trained
    loop = LoopConfig(replan="every", replan_every=3, max_steps=6)
    a = tmp_path / "a.json"
    evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=1, seed=5, loop=loop, out=a, progress=False)
    first = json.loads(a.read_text())["episodes"]
    assert [e["seed"] for e in first] == [5]
    summary = evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=2, seed=5, loop=loop, out=a,
                                   progress=False, video_dir=tmp_path / "video", video_episodes=2)
    episodes = json.loads(a.read_text())["episodes"]
    assert episodes[0] == first[0]  # kept, not re-run
    assert [e["seed"] for e in episodes] == [5, 6] and summary["episodes"] == 2
    assert all(e["planner_calls"] == 2 for e in episodes)  # steps 0 and 3 of 6
    assert len(episodes[0]["tcp_path"]) == 6 and episodes[0]["tcp_path"] != episodes[1]["tcp_path"]
    assert (tmp_path / "video" / "PushCube-v1_seed6.gif").is_file()
    assert "| success |" in a.with_suffix(".md").read_text()
    b = tmp_path / "b.json"
    evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=2, seed=5, loop=loop, out=b, progress=False)
    timing = {"seconds", "seconds_to_success", "planner_latency", "policy_latency"}
    strip = [{k: v for k, v in e.items() if k not in timing} for e in episodes]
    assert strip == [{k: v for k, v in e.items() if k not in timing} for e in json.loads(b.read_text())["episodes"]]
    with pytest.raises(RoboFlow4DError, match="other settings"):
        evaluate_closed_loop("PushCube-v1", policy.parent, None, episodes=2, seed=5, loop=loop, out=a,
                             progress=False)
