"""eval refuses, before any simulator starts, a task it does not know and models made for another task or for
each other's other settings (roboflow4d.evaluate.compatibility)."""

import json
import shutil
from pathlib import Path

import pytest

from roboflow4d.cli import main
from roboflow4d.demo import shipped_pair
from roboflow4d.envs.maniskill import INSTRUCTIONS
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.compatibility import check_loop_models

PLANNER, POLICY = shipped_pair("PushCube-v1")


def _copy_with(folder: Path, tmp_path: Path, config: str, edit) -> Path:
    """A copy of a shipped folder whose JSON ``edit`` changed."""
    copy = tmp_path / folder.name
    shutil.copytree(folder, copy)
    meta = json.loads((copy / config).read_text())
    edit(meta)
    (copy / config).write_text(json.dumps(meta))
    return copy


def test_the_shipped_pair_passes_on_its_own_task():
    check_loop_models("PushCube-v1", POLICY, PLANNER)
    check_loop_models("PushCube-v1", POLICY, "oracle")


def test_an_unknown_task_is_refused_with_the_known_ones(tmp_path, capsys):
    with pytest.raises(RoboFlow4DError, match=r"unknown or unsupported env id 'PickCub-v1'.*PickCube-v1"):
        check_loop_models("PickCub-v1", POLICY, None)
    # and from the command line, as one line, before any episode or file
    assert main(["eval", "--env", "PickCub-v1", "--policy", str(POLICY), "--episodes", "1",
                 "--out", str(tmp_path / "r.json")]) != 0
    assert capsys.readouterr().err.strip().count("\n") == 0 and not (tmp_path / "r.json").exists()


def test_a_policy_trained_on_another_task_is_refused():
    with pytest.raises(RoboFlow4DError, match=r"the policy .* was trained on 'push the cube to the goal region', "
                                              r"not PickCube-v1 \('pick up"):
        check_loop_models("PickCube-v1", POLICY, None)


def test_a_planner_trained_on_another_task_is_refused(tmp_path):
    picking = _copy_with(POLICY, tmp_path, "policy_config.json",
                         lambda m: m.update(trained_on={"instructions": [INSTRUCTIONS["PickCube-v1"]]}))
    check_loop_models("PickCube-v1", picking, "oracle")
    with pytest.raises(RoboFlow4DError, match=r"the planner .* was trained on 'push the cube to the goal region'"):
        check_loop_models("PickCube-v1", picking, PLANNER)


def test_folders_that_name_no_task_are_not_refused(tmp_path):
    legacy = _copy_with(POLICY, tmp_path, "policy_config.json", lambda m: m.pop("trained_on"))
    check_loop_models("PickCube-v1", legacy, "oracle")


def test_a_planner_of_other_flow_settings_is_refused(tmp_path):
    other = _copy_with(PLANNER, tmp_path, "config.json", lambda m: m["model"].update(num_points=16))
    with pytest.raises(RoboFlow4DError, match=r"reads plans of N=32 points and K=10 keyframes, the planner .* "
                                              r"makes N=16, K=10"):
        check_loop_models("PushCube-v1", POLICY, other)


def test_demo_names_the_tasks_it_has_checkpoints_for(tmp_path, capsys):
    from roboflow4d.demo import shipped_pair

    assert shipped_pair("PushCube-v1") == (PLANNER, POLICY)
    assert main(["demo", "--task", "PickCub-v1", "--out", str(tmp_path / "d")]) != 0
    assert "unknown or unsupported env id 'PickCub-v1'" in capsys.readouterr().err
    pick_planner, pick_policy = shipped_pair("PickCube-v1")
    assert (pick_planner.name, pick_policy.name) == ("pickcube-pick-goal", "pickcube-dit-cpu-tiny")
    check_loop_models("PickCube-v1", pick_policy, pick_planner)  # the PickCube pair passes on its own task
    with pytest.raises(RoboFlow4DError, match="no checkpoints of StackCube-v1 are shipped; --task one of PickCube-v1, "
                                              "PushCube-v1"):
        shipped_pair("StackCube-v1")
    assert not (tmp_path / "d").exists()
