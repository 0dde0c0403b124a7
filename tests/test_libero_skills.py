"""The scripted LIBERO expert's skills beyond pick-and-place, each on a real task read off its BDDL goal:
opening a drawer, turning on the stove, placements in a row, two objects into one basket, a bowl under an
open drawer, a pot by its handle, a book turned to fit a slot, and the clear refusal of a hinged door."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO is an extra: make setup-libero")

from roboflow4d.errors import RoboFlow4DError  # noqa: E402

pytestmark = pytest.mark.sim


def _run(env_id: str, seed: int, config=None):
    from roboflow4d.envs.libero import LiberoScene
    from roboflow4d.envs.libero_expert import run_expert

    scene = LiberoScene(env_id)
    try:
        scene.reset_random(seed)
        goal = scene.env.env.parsed_problem["goal_state"]
        before = [bool(scene.env.env._eval_predicate(p)) for p in goal]
        rollout = run_expert(scene, max_steps=scene.task.max_steps, config=config)
        after = [bool(scene.env.env._eval_predicate(p)) for p in goal]
        return rollout, before, after
    finally:
        scene.close()


def test_the_expert_opens_a_drawer_by_its_handle():
    rollout, before, after = _run("libero_goal/0", 0)  # "open the middle drawer of the cabinet"
    assert before == [False] and after == [True] and rollout.succeeded
    closes = rollout.actions[:, -1] > 0
    assert not closes[0] and closes[-1]  # comes open, and holds the handle while the pull opens the drawer
    pulled = rollout.actions[closes, :3]
    assert np.linalg.norm(pulled.mean(0)) > 0.3  # the held hand moves (a pull), not only grips


def test_the_hand_points_down_into_a_drawer_past_a_plate_in_front_of_it():
    # placement 104 stands the plate in front of the cabinet: the horizontal hand met it below the handle and
    # stopped short of the bar, with every grasp variant; tipped down 0.35 rad it clears the plate
    rollout, before, after = _run("libero_goal/0", 104)  # "open the middle drawer of the cabinet"
    assert before == [False] and after == [True] and rollout.succeeded


def test_a_leaning_hand_takes_the_bowl_from_beside_the_open_drawer():
    # placement 100: the opened top drawer overhangs the bowl, and the upright hand meets it above the rim with
    # every one of the first four grasp variants; leaning away from it, the hand clears it
    from roboflow4d.envs.libero_expert import GRASP_VARIANTS, ExpertConfig

    assert GRASP_VARIANTS[6] == ExpertConfig(lean=True, grasp_shift=-0.015)
    rollout, before, after = _run("libero_goal/3", 100, GRASP_VARIANTS[6])  # "open the top drawer and put the
    assert before == [False] and after == [True] and rollout.succeeded  # bowl inside" (the opening is implied)


def test_the_expert_turns_the_stove_on():
    rollout, before, after = _run("libero_goal/7", 0)  # "turn on the stove"
    assert before == [False] and after == [True] and rollout.succeeded
    turns = np.abs(rollout.actions[:, 5])  # the hand turns about the vertical while it holds the knob
    assert turns[rollout.actions[:, -1] > 0].max() > 0.5


def test_the_expert_does_two_placements_in_the_goals_order():
    rollout, before, after = _run("libero_10/4", 0)  # the white mug on the left plate, the other on the right
    assert before == [False, False] and after == [True, True] and rollout.succeeded
    grasps = np.flatnonzero(np.diff((rollout.actions[:, -1] > 0).astype(int)) == 1)
    assert len(grasps) == 2  # closes twice: one grasp per mug


def test_two_objects_into_one_basket_leave_each_other_room():
    # the first can goes down off the basket's centre, so that the second fits beside it (placement 104: both
    # cans aimed at the centre and halfway to the rim left the second on the first, with every grasp variant)
    rollout, before, after = _run("libero_10/0", 104)  # the alphabet soup and the tomato sauce in the basket
    assert before == [False, False] and after == [True, True] and rollout.succeeded


def test_a_hinged_door_is_refused_by_name():
    with pytest.raises(RoboFlow4DError, match=r"libero_10/9: the scripted expert cannot close a hinged door "
                                              r"\(microwave_1\)"):
        _run("libero_10/9", 0)  # "put the yellow and white mug in the microwave and close it"


def test_the_expert_opens_a_drawer_then_puts_the_bowl_under_it_inside():
    # the open drawer overhangs the bowl: the hand grasps the rim on a side clear of it, and the bowl is carried
    # out from under the drawer before it rises
    rollout, before, after = _run("libero_goal/3", 0)  # "open the top drawer and put the bowl inside"
    assert before == [False] and after == [True] and rollout.succeeded
    assert len(rollout.actions) <= 300  # inside the suite's step budget


def test_the_expert_holds_a_moka_pot_by_its_handle():
    from roboflow4d.envs.libero import LiberoScene
    from roboflow4d.envs.libero_expert import TaskExpert

    scene = LiberoScene("libero_10/2")  # "turn on the stove and put the moka pot on it"
    try:
        scene.reset_random(0)
        expert = TaskExpert(scene)
        pot = expert._points("moka_pot_1")
        grasp, _ = expert._grasp_plan("moka_pot_1", pot)
        body = scene.sim.data.body_xpos[scene.env.env.obj_body_id["moka_pot_1"]]
        assert np.linalg.norm(grasp[:2] - body[:2]) > 0.04  # out at the handle, not over the pot
    finally:
        scene.close()
    rollout, before, after = _run("libero_10/2", 0)
    assert before == [False, False] and after == [True, True] and rollout.succeeded


def test_the_expert_turns_a_book_to_fit_the_caddys_slot():
    rollout, before, after = _run("libero_10/5", 100)  # "pick up the book and place it in the back compartment ..."
    assert before == [False] and after == [True] and rollout.succeeded
    held = rollout.actions[:, -1] > 0
    assert np.abs(rollout.actions[held, 5]).max() > 0.2  # the hand turns about the vertical while it carries
