"""Every LIBERO task read off its BDDL problem as the scripted expert's steps (parsing only, no simulator)."""

import os

import pytest

from roboflow4d.envs.libero_tasks import CLOSE, OPEN, PLACE, PUSH, TURN_ON, Step, task_steps
from roboflow4d.errors import RoboFlow4DError

pytestmark = pytest.mark.sim  # reads the installed LIBERO benchmark (the libero extra, make setup-libero)
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


@pytest.fixture(scope="module")
def problems() -> dict[tuple[str, str], dict]:
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    found = {}
    for name in SUITES:
        suite = benchmark.get_benchmark_dict()[name]()
        for i in range(suite.n_tasks):
            task = suite.get_task(i)
            bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
            found[name, task.name] = robosuite_parse_problem(bddl)
    return found


def test_every_task_of_every_suite_has_steps_for_each_of_its_goal_predicates(problems):
    assert len(problems) == 130
    for key, problem in problems.items():
        steps = task_steps(problem)
        assert len(steps) >= len(problem["goal_state"]), key


def test_the_steps_the_goal_leaves_implied(problems):
    def by_name(suffix: str) -> dict:  # the task whose name (its BDDL file's) ends so
        return next(p for (_, name), p in problems.items() if name.endswith(suffix))

    # a closed drawer is opened before the bowl goes in
    assert task_steps(by_name("open_the_top_drawer_and_put_the_bowl_inside")) == [
        Step(OPEN, "wooden_cabinet_1_top_region"), Step(PLACE, "akita_black_bowl_1", "wooden_cabinet_1_top_region")]
    # the drawer starts open; the goal lists its closing first, the expert closes it after the bowl is in
    assert task_steps(by_name("put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it")) == [
        Step(PLACE, "akita_black_bowl_1", "white_cabinet_1_bottom_region"),
        Step(CLOSE, "white_cabinet_1_bottom_region")]
    assert task_steps(by_name("push_the_plate_to_the_front_of_the_stove")) == [
        Step(PUSH, "plate_1", "main_table_stove_front_region")]
    assert task_steps(by_name("turn_on_the_stove_and_put_the_moka_pot_on_it")) == [
        Step(TURN_ON, "flat_stove_1"), Step(PLACE, "moka_pot_1", "flat_stove_1_cook_region")]
    # the cabinet's top is a surface, not a drawer
    assert task_steps(by_name("put_the_bowl_on_top_of_the_cabinet")) == [
        Step(PLACE, "akita_black_bowl_1", "wooden_cabinet_1_top_side")]
    mug = task_steps(by_name("put_the_yellow_and_white_mug_in_the_microwave_and_close_it"))
    assert [s.kind for s in mug][-2:] == [PLACE, CLOSE] and mug[-1].subject == "microwave_1"


def test_a_goal_predicate_without_a_step_is_named():
    problem = {"problem_name": "demo_task", "language_instruction": "stack them", "initial_state": [],
               "regions": {}, "fixtures": {}, "goal_state": [["stacked", "a", "b"]]}
    with pytest.raises(RoboFlow4DError, match="demo_task: the scripted expert has no step for the goal predicate "
                                              "'stacked'"):
        task_steps(problem)
