"""The closed loop on the real PushCube-v1 env: query points, the eval harness, determinism, resumption."""

import json

import numpy as np
import pytest
from tiny import TINY as TINY_MODEL
from tiny import TINY_POLICY

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
from roboflow4d.fileio import write_json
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
    from roboflow4d.loop.adapters import WorldModelPlanner
    from roboflow4d.loop.maniskill import ManiSkillLoopEnv
    from roboflow4d.model.plan_request import ModelSpec

    env = ManiSkillLoopEnv("PushCube-v1", max_steps=5)
    try:
        obs = env.reset(3)

        spec = ModelSpec("none", history=2, first_frame=False, num_points=16, num_keyframes=4, uses_camera=False,
                         image_size=64)
        planner = WorldModelPlanner(type("Backend", (), {"spec": spec})(), env.instruction, env.link_seg_ids)
        uv = planner.query_points(obs)
    finally:
        env.close()
    assert uv.shape == (16, 2)
    rows, cols = np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)
    assert np.isin(obs["segmentation"][rows, cols], env.link_seg_ids).all()
    assert len({(r, c) for r, c in zip(rows, cols, strict=True)}) == 16  # distinct pixels


def test_pickcube_reports_its_progress_flags_and_forgets_them_on_reset():
    from roboflow4d.loop.maniskill import ManiSkillLoopEnv

    env = ManiSkillLoopEnv("PickCube-v1", max_steps=5)
    try:
        env.reset(0)
        assert env.milestones() == {}
        for _ in range(2):
            env.step(np.zeros(8))
        flags = env.milestones()
        env.reset(1)
        after_reset = env.milestones()
    finally:
        env.close()
    # success and the "static" flags are not milestones; two steps from rest grasp and place nothing
    assert flags == {"is_grasped": False, "is_obj_placed": False} and after_reset == {}


def test_nothing_is_held_at_a_reset_whatever_the_scene_held_before():
    """At a reset the task's contact query still reads the contacts of what ran before (the motion planner's
    solve, the last episode's grasp): the reset frames of the expert's replay and of the loop say no grasp."""
    from roboflow4d.config import FlowConfig
    from roboflow4d.envs.maniskill import make_env, plan_demo
    from roboflow4d.loop.maniskill import ManiSkillLoopEnv
    from roboflow4d.loop.oracle import ExpertReplay

    planning = make_env("PickCube-v1", render=False)
    env = ManiSkillLoopEnv("PickCube-v1", max_steps=200)
    try:
        expert = ExpertReplay.solve(planning, 1000, FlowConfig().segments)  # frame 0 read "grasped" before the fix
        assert not expert.grasps[0].any() and expert.grasps.any()
        env.reset(1000)
        held = False
        for action in plan_demo(planning, 1000):  # the expert's episode, stepped in the loop's env
            frame, _ = env.step(action)
            held = held or bool(frame["grasp_flags"].all())
        after = env.reset(1001)
    finally:
        env.close()
        planning.close()
    assert held and after["grasp_flags"].shape == (1,) and not after["grasp_flags"].any()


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


def test_eval_stopped_by_sigterm_mid_run_resumes_to_the_episodes_of_an_uninterrupted_run(trained, tmp_path):
    """A real ``roboflow4d eval`` process, stopped once its first episode is recorded; re-run, it runs only the
    rest. Episodes compare whole but for their wall-clock timings, which no two runs share."""
    import signal

    from stopping import run_cli, stop_when

    world, policy = trained
    args = ["eval", "--env", "PushCube-v1", "--policy", str(policy.parent), "--planner", str(world), "--episodes",
            "3", "--seed", "5", "--max-steps", "6", "--replan", "every", "--replan-every", "3"]

    def run(out):
        run_cli([*args, "--out", str(out)])
        return json.loads(out.read_text())["episodes"]

    straight = run(tmp_path / "straight.json")
    stopped = tmp_path / "stopped.json"
    code, err = stop_when([*args, "--out", str(stopped)], stopped.is_file)
    kept = json.loads(stopped.read_text())["episodes"]
    said = f"exit {code}, {len(kept)} episodes kept; stderr: {err[-1500:]}"
    assert code == 128 + signal.SIGTERM, said
    assert 1 <= len(kept) < 3, said
    resumed = run(stopped)
    assert resumed[:len(kept)] == kept  # taken over, not run again
    timing = {"seconds", "seconds_to_success", "planner_latency", "policy_latency"}
    assert [{k: v for k, v in e.items() if k not in timing} for e in resumed] == \
        [{k: v for k, v in e.items() if k not in timing} for e in straight]


def test_eval_in_worker_processes_matches_one_process_and_resumes(trained, tmp_path):
    world, policy = trained
    loop = LoopConfig(replan="every", replan_every=3, max_steps=6)
    one = tmp_path / "one.json"
    evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=3, seed=5, loop=loop, out=one, progress=False)
    sequential = json.loads(one.read_text())
    # an interrupted parallel run left a part file holding the first episode
    many = tmp_path / "many.json"
    write_json(tmp_path / "many.part1.json", {**sequential, "episodes": sequential["episodes"][:1]})
    summary = evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=3, seed=5, loop=loop, out=many,
                                   progress=False, workers=2)
    episodes = json.loads(many.read_text())["episodes"]
    assert episodes[0] == sequential["episodes"][0]  # taken over from the part file, timings and all
    timing = {"seconds", "seconds_to_success", "planner_latency", "policy_latency"}
    strip = [{k: v for k, v in e.items() if k not in timing} for e in episodes]
    assert strip == [{k: v for k, v in e.items() if k not in timing} for e in sequential["episodes"]]
    assert summary["episodes"] == 3 and not list(tmp_path.glob("many.part*"))
    write_json(tmp_path / "many.part0.json", {**sequential, "meta": {**sequential["meta"], "seed": 0}})
    with pytest.raises(RoboFlow4DError, match="many.part0.json holds results of other settings"):
        evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=4, seed=5, loop=loop, out=many,
                             progress=False, workers=2)


def test_oracle_plan_starts_at_the_gripper_and_follows_the_expert():
    from roboflow4d.loop.maniskill import ManiSkillLoopEnv
    from roboflow4d.loop.oracle import OraclePlanner

    env = ManiSkillLoopEnv("PushCube-v1", max_steps=5)
    oracle = None
    try:
        obs = env.reset(0)
        oracle = OraclePlanner("PushCube-v1", env.link_seg_ids, num_points=16, num_keyframes=6)
        oracle.reseed(0)
        plan = oracle.plan([obs])
        assert plan.shape == (1, 16, 6, 3) and np.isfinite(plan).all()
        # at reset the robot is where the expert starts: the plan's first keyframe is the points themselves
        from roboflow4d.geometry import project

        uv, z = project(plan[0, :, 0], obs["intrinsic"], obs["extrinsic"])
        cols, rows = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        assert np.isin(obs["segmentation"][rows, cols], env.link_seg_ids).all()  # they project onto the gripper
        depth = obs["depth"].astype(np.float32) * 1e-3
        np.testing.assert_allclose(z, depth[rows, cols], atol=0.005)  # at the depth the camera sees there
        assert np.linalg.norm(plan[0, :, 0].mean(0) - obs["tcp_pose"][:3]) < 0.08
        moved = np.linalg.norm(plan[0, :, -1] - plan[0, :, 0], axis=-1)
        assert moved.min() > 0.03  # the reach moves every point several centimetres
        spread = np.linalg.norm(plan[0, :, -1] - plan[0, :, -1].mean(0), axis=-1)
        assert spread.max() < 0.15  # rigidly attached points stay together
        oracle.expert = None
        with pytest.raises(RoboFlow4DError, match="motion planner did not solve it"):
            oracle.plan([obs])
    finally:
        env.close()
        if oracle is not None:
            oracle.close()


def test_eval_with_the_oracle_planner(trained, tmp_path):
    """Two episodes of 20 steps, a new exact plan every action chunk (4 steps), as the reproduction's oracle
    arm runs: a plan at steps 0, 4, ..., 16 of each, the episodes as seeded, and the same again when re-run."""
    _, policy = trained
    loop = LoopConfig(replan="every", replan_every=1, replan_unit="chunk", max_steps=20)
    summary = evaluate_closed_loop("PushCube-v1", policy, "oracle", episodes=2, seed=0, loop=loop,
                                   out=tmp_path / "r.json", progress=False)
    record = json.loads((tmp_path / "r.json").read_text())
    assert record["meta"]["planner"] == "oracle" and summary["faults"]["error"] == 0
    assert [e["seed"] for e in record["episodes"]] == [0, 1]
    for episode in record["episodes"]:
        if not episode["success"]:  # a tiny policy, trained for a few steps, does not push the cube home
            # the first plan at reset, then one per chunk (plan_steps lists those after step 0)
            assert episode["steps"] == 20 and episode["planner_calls"] == 5 and episode["plan_steps"] == [4, 8, 12, 16]
            assert episode["fallbacks"] == {"last_plan": 0, "no_plan": 0}
    assert record["episodes"][0]["tcp_path"] != record["episodes"][1]["tcp_path"]
    evaluate_closed_loop("PushCube-v1", policy, "oracle", episodes=2, seed=0, loop=loop, out=tmp_path / "again.json",
                         progress=False)
    again = json.loads((tmp_path / "again.json").read_text())
    assert [_episode_without_timings(e) for e in again["episodes"]] == [_episode_without_timings(e)
                                                                         for e in record["episodes"]]


def _episode_without_timings(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in ("seconds", "seconds_to_success", "planner_latency",
                                                          "policy_latency")}


def test_a_zero_plan_offset_changes_no_episode_of_the_oracle_arm(trained, tmp_path):
    _, policy = trained
    loop = LoopConfig(max_steps=12)
    for name, offset in (("plain", None), ("zero", 0.0), ("far", 0.08)):
        evaluate_closed_loop("PushCube-v1", policy, "oracle", episodes=1, seed=0, loop=loop,
                             out=tmp_path / f"{name}.json", progress=False, plan_offset=offset)
    plain, zero, far = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("plain", "zero", "far"))
    assert zero["meta"]["plan_offset"] == 0.0 and "plan_offset" not in plain["meta"]
    assert _episode_without_timings(zero["episodes"][0]) == _episode_without_timings(plain["episodes"][0])
    assert far["episodes"][0]["tcp_path"] != plain["episodes"][0]["tcp_path"]  # the policy follows its plans


def test_plan_error_compares_every_plan_of_the_world_model_with_the_oracles(trained, tmp_path):
    world, policy = trained
    summary = evaluate_closed_loop("PushCube-v1", policy, world, episodes=1, seed=0, loop=LoopConfig(max_steps=12),
                                   out=tmp_path / "r.json", progress=False, plan_error=True)
    record = json.loads((tmp_path / "r.json").read_text())
    [episode] = record["episodes"]
    errors = episode["plan_errors"]
    assert record["meta"]["plan_error"] is True and len(errors) == episode["planner_calls"] >= 1
    assert errors[0]["atomic_task"] == 0  # at reset the expert is reaching
    assert all(0 <= e["goal_error"] <= e["horizon_l2"] < 2.0 for e in errors)
    assert summary["plan_error"]["all"]["plans"] == len(errors)
    # PushCube has no grasp flags to disagree: every reference holds
    assert all(e["grasp_agrees"] is True for e in errors)
    assert summary["plan_error"]["matched"]["all"]["plans"] == len(errors)


def test_eval_with_a_served_planner_runs_the_same_episodes_as_in_process(trained, tmp_path):
    from roboflow4d.fileio import file_digest
    from roboflow4d.model.roboflow4d import RoboFlow4D
    from roboflow4d.serve.server import BackgroundServer, PlanService

    world, policy = trained
    loop = LoopConfig(replan="every", replan_every=3, max_steps=6)
    local, remote = tmp_path / "local.json", tmp_path / "remote.json"
    evaluate_closed_loop("PushCube-v1", policy.parent, world, episodes=2, seed=5, loop=loop, out=local,
                         progress=False, plan_error=True)
    token = tmp_path / "token"
    token.write_text("a-token-for-this-test-only\n")
    service = PlanService(RoboFlow4D.from_pretrained(world), file_digest(world / "model.safetensors"),
                          token="a-token-for-this-test-only")
    with BackgroundServer(service) as server:
        with pytest.raises(RoboFlow4DError, match="refused the connection \\(401\\)|answered 401"):
            evaluate_closed_loop("PushCube-v1", policy.parent, server.url, episodes=1, seed=5, loop=loop,
                                 out=tmp_path / "x.json", progress=False)
        evaluate_closed_loop("PushCube-v1", policy.parent, server.url, episodes=2, seed=5, loop=loop, out=remote,
                             progress=False, plan_error=True, planner_token_file=token)
    timing = {"seconds", "seconds_to_success", "planner_latency", "policy_latency"}
    runs = [[{k: v for k, v in e.items() if k not in timing} for e in json.loads(p.read_text())["episodes"]]
            for p in (local, remote)]
    assert runs[0] == runs[1] and all(e["planner_calls"] == 2 for e in runs[1])
    meta = [json.loads(p.read_text())["meta"] for p in (local, remote)]
    assert meta[0]["weights_sha256"] == meta[1]["weights_sha256"] and meta[1]["planner"] == server.url
