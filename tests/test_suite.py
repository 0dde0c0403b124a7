"""eval-suite without the simulator: what it refuses before any episode, the record and table it writes, and a
resume that runs only the episodes an interruption left (roboflow4d.evaluate.suite)."""

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

from roboflow4d.demo import shipped_pair
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate import closed_loop, suite
from roboflow4d.loop.config import LoopConfig

TASKS = {0: "put the soup in the basket", 1: "put the cheese in the basket", 2: "put the milk in the basket"}


@pytest.fixture
def fake_suite(monkeypatch):
    """libero_object as three tasks with the instructions of TASKS (no LIBERO needed)."""
    import roboflow4d.envs.libero as libero

    def get_task(env_id):
        name, index = libero.parse_env_id(env_id)
        return SimpleNamespace(instruction=TASKS[index] if name == "libero_object" else f"other {index}")

    monkeypatch.setattr(libero, "get_task", get_task)
    monkeypatch.setattr(libero, "suite_size", lambda name: len(TASKS))


def _policy(tmp_path: Path, name: str, instructions) -> Path:
    """A copy of the shipped PushCube policy that says it was trained on ``instructions``."""
    copy = tmp_path / name
    shutil.copytree(shipped_pair("PushCube-v1")[1], copy)
    meta = json.loads((copy / "policy_config.json").read_text())
    meta["trained_on"] = {"instructions": list(instructions)}
    (copy / "policy_config.json").write_text(json.dumps(meta))
    return copy


def _episode(seed: int, success: bool) -> dict:
    """An episode as ClosedLoop's result reads in a results file."""
    return {"seed": seed, "success": success, "steps": 10, "seconds": 2.0, "steps_to_success": 10 if success else None,
            "seconds_to_success": 2.0 if success else None, "planner_latency": [], "policy_latency": [0.01],
            "planner_calls": 3, "plan_steps": [], "faults": {"planner": 0}, "fallbacks": {"no_plan": 0}}


def _run(policy, out, tasks=None, episodes=4):
    return suite.evaluate_suite("libero_object", str(policy), None, tasks=tasks, episodes=episodes,
                                loop_for=lambda env: LoopConfig(max_steps=280), out_dir=out)


def test_the_suite_record_pairs_each_initial_state_and_a_resume_runs_only_what_was_left(fake_suite, monkeypatch,
                                                                                       tmp_path):
    policy = _policy(tmp_path, "dp", TASKS.values())
    ran, stop_at = [], {"task": "libero_object/1"}

    def fake_run_episodes(job, seeds, out, done, **_):
        ran.append((job.env_id, tuple(seeds)))
        for seed in seeds:
            if job.env_id == stop_at["task"] and seed == 2:
                raise KeyboardInterrupt  # interrupted after two episodes of task 1
            done[seed] = _episode(seed, success=(seed + int(job.env_id[-1])) % 2 == 0)
            closed_loop._write_results(out, job.meta(), done)

    monkeypatch.setattr(closed_loop, "_run_episodes", fake_run_episodes)
    with pytest.raises(KeyboardInterrupt):
        _run(policy, tmp_path / "out")
    stop_at["task"] = None
    table = _run(policy, tmp_path / "out")
    assert ran == [("libero_object/0", (0, 1, 2, 3)), ("libero_object/1", (0, 1, 2, 3)),
                   ("libero_object/1", (2, 3)), ("libero_object/2", (0, 1, 2, 3))]
    record = json.loads((tmp_path / "out" / "suite.json").read_text())
    assert [row["successes"] for row in record["tasks"]] == [2, 2, 2]
    assert record["tasks"][1]["success_by_state"] == {"0": False, "1": True, "2": False, "3": True}
    assert record["success_rate"] == 0.5 and record["episodes"] == 12 and record["seconds"] == 24.0
    assert record["mean_plans_per_episode"] == 3.0
    assert set(record["tasks"][0]["weights_sha256"]) == {"policy"}
    assert "| 1 | put the cheese in the basket | 2/4 = 50% |" in table
    assert "**6/12 = 50.0%** (3 tasks x 4 initial states)" in table
    assert (tmp_path / "out" / "suite.md").read_text() == table


def test_bad_suites_and_task_ids_are_refused_with_the_valid_ones(fake_suite, tmp_path):
    policy = _policy(tmp_path, "dp", TASKS.values())
    with pytest.raises(RoboFlow4DError, match="suite 'libero_100': choose libero_spatial, libero_object"):
        suite.evaluate_suite("libero_100", str(policy), None, tasks=None, episodes=1, loop_for=None,
                             out_dir=tmp_path / "out")
    with pytest.raises(RoboFlow4DError, match=r"libero_object has tasks 0..2; got --tasks 1 7"):
        _run(policy, tmp_path / "out", tasks=[1, 7])
    assert not (tmp_path / "out").exists()


def test_a_policy_of_another_suite_and_a_missing_task_folder_are_refused_before_any_episode(fake_suite, monkeypatch,
                                                                                            tmp_path):
    monkeypatch.setattr(closed_loop, "_run_episodes", lambda *a, **k: pytest.fail("an episode ran"))
    spatial = _policy(tmp_path, "spatial", ["other 0", "other 1", "other 2"])
    with pytest.raises(RoboFlow4DError, match=r"the policy .*spatial was not trained on 3 of the 3 tasks of "
                                              r"libero_object \(e.g. task 0, 'put the soup in the basket'\)"):
        _run(spatial, tmp_path / "out")
    for task in (0, 1):  # per-task folders, the one of task 2 missing
        _policy(tmp_path, f"dp{task}", [TASKS[task]])
    with pytest.raises(RoboFlow4DError, match=r"no policy for task 2 of libero_object \(.*dp2 holds no "
                                              r"policy_config.json; 1 of 3 tasks lack one\)"):
        _run(tmp_path / "dp{task}", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _record(successes: dict[int, list[bool]]) -> dict:
    """A suite.json of libero_object with these per-state successes per task."""
    rows = [{"task": t, "success_by_state": {str(s): ok for s, ok in enumerate(states)}} for t, states in
            successes.items()]
    wins, total = sum(sum(v) for v in successes.values()), sum(len(v) for v in successes.values())
    return {"tasks": rows, "successes": wins, "episodes": total, "success_rate": wins / total}


def test_the_paper_table_pairs_each_plan_arm_with_its_base_per_task_and_state(tmp_path, capsys):
    from script_loader import load_script

    from roboflow4d.evaluate.stats import mcnemar_exact

    table = load_script("libero_table")
    base = {0: [True, False, False, True], 1: [False, False, True, True]}
    plans = {0: [True, True, True, True], 1: [True, False, True, False]}  # 3 gained, 1 lost
    for arm, outcomes in (("dp", base), ("dp-plans", plans)):
        (tmp_path / "libero_object" / arm).mkdir(parents=True)
        (tmp_path / "libero_object" / arm / "suite.json").write_text(json.dumps(_record(outcomes)))
    table.main([str(tmp_path), "--out", str(tmp_path / "table.json")])
    printed = capsys.readouterr().out
    assert "| DP (measured) | - | 50.0 (4/8) | - | - | - |" in printed  # no average without all four suites
    assert "| DP + RoboFlow4D (measured) | - | 75.0 (6/8) | - | - | - |" in printed
    assert "| DP + RoboFlow4D (paper) | 89.8 | 93.2 | 85.2 | 72.0 | 85.1 |" in printed
    (row,) = json.loads((tmp_path / "table.json").read_text())["paired"]
    assert (row["seeds"], row["only_a"], row["only_b"], row["both"]) == (8, 1, 3, 3)
    assert row["p_value"] == mcnemar_exact(1, 3) and row["difference"] == 0.25
    low, high = row["difference_95"]
    assert low < 0.25 < high


def test_the_debounced_atomic_rule_is_paired_with_the_undebounced_one(tmp_path, capsys):
    from script_loader import load_script

    table = load_script("libero_table")
    before = {0: [True, False, False, True]}
    after = {0: [True, True, False, True]}
    for arm, outcomes in (("dp-plans-atomic1", before), ("dp-plans-atomic3", after)):
        (tmp_path / "libero_goal" / arm).mkdir(parents=True)
        (tmp_path / "libero_goal" / arm / "suite.json").write_text(json.dumps(_record(outcomes)))
    table.main([str(tmp_path), "--out", str(tmp_path / "table.json")])
    assert "| DP + RoboFlow4D, a plan per atomic task, debounced over 3 steps (measured) | - | - | 75.0 (3/4)" \
        in capsys.readouterr().out
    (row,) = json.loads((tmp_path / "table.json").read_text())["paired"]
    assert (row["arm"], row["base"], row["only_a"], row["only_b"]) == ("dp-plans-atomic3", "dp-plans-atomic1", 0, 1)
