"""The plan-error ladder's offset planner and the in-loop plan error, on stand-in planners."""

import numpy as np
import pytest

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.loop.ladder import OffsetPlanner, offset_plans, random_offset
from roboflow4d.loop.plan_error import ReferencedPlanner, plan_errors, summarise_plan_errors


class RandomPlanner:
    """Plans (1, N, K, 3) drawn from its own generator, reseeded per episode, like the real planners."""

    history, first_frame = 2, False

    def __init__(self, points=5, keyframes=4):
        self.shape = (1, points, keyframes, 3)
        self.reseed(0)

    def reseed(self, seed):
        self.rng = np.random.default_rng(seed)
        self.last_query_points = np.zeros((self.shape[1], 2))

    def plan(self, history):
        return self.rng.normal(size=self.shape).astype(np.float32)


def test_an_offset_moves_the_goal_keyframe_fully_the_first_not_and_those_between_in_proportion():
    plans = np.zeros((2, 3, 5, 3), np.float32)
    moved = offset_plans(plans, np.array([0.04, 0.0, 0.0]))
    np.testing.assert_allclose(moved[..., 0], np.broadcast_to([0, 0.01, 0.02, 0.03, 0.04], (2, 3, 5)), atol=1e-7)
    assert (moved[..., 1:] == 0).all() and moved.dtype == np.float32


def test_random_offsets_have_the_length_asked_and_no_preferred_direction():
    rng = np.random.default_rng(0)
    offsets = np.stack([random_offset(0.02, rng) for _ in range(4000)])
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 0.02, rtol=1e-9)
    assert np.abs(offsets.mean(0)).max() < 0.02 * 0.05  # uniform on the sphere: the mean is near 0


def test_a_zero_offset_gives_the_planners_own_plans_and_its_draws_are_untouched():
    alone, wrapped = RandomPlanner(), OffsetPlanner(RandomPlanner(), 0.0)
    for seed in (3, 4):
        alone.reseed(seed)
        wrapped.reseed(seed)
        for _ in range(3):
            np.testing.assert_array_equal(wrapped.plan([]), alone.plan([]))
    assert wrapped.history == 2 and wrapped.first_frame is False  # the wrapped planner's, for the loop


def test_an_offset_of_r_sends_the_goal_exactly_r_away_and_is_the_same_for_the_same_seed():
    base, wrapped = RandomPlanner(), OffsetPlanner(RandomPlanner(), 0.08)
    base.reseed(7)
    wrapped.reseed(7)
    plan, moved = base.plan([]), wrapped.plan([])
    shift = moved[0, :, -1] - plan[0, :, -1]
    np.testing.assert_allclose(np.linalg.norm(shift, axis=-1), 0.08, atol=1e-6)  # every point, the same vector
    np.testing.assert_array_equal(moved[0, :, 0], plan[0, :, 0])
    wrapped.reseed(7)
    np.testing.assert_array_equal(wrapped.plan([]), moved)


def test_several_lengths_are_drawn_from_and_bad_lengths_are_refused():
    wrapped = OffsetPlanner(RandomPlanner(), [0.01, 0.05])
    base = RandomPlanner()
    wrapped.reseed(1)
    base.reseed(1)
    lengths = {round(float(np.linalg.norm((wrapped.plan([]) - base.plan([]))[0, 0, -1])), 4) for _ in range(40)}
    assert lengths == {0.01, 0.05}
    with pytest.raises(RoboFlow4DError, match="lengths >= 0 in metres"):
        OffsetPlanner(RandomPlanner(), -0.01)


class FixedReference:
    """An oracle stand-in: its plan is the given one, for the points it is given."""

    def __init__(self, plan, segment=1):
        self.plan_value, self.last_segment, self.expert, self.seen = plan, segment, object(), []

    def reseed(self, seed):
        pass

    def plan(self, history, uv=None):
        self.seen.append(uv)
        if self.plan_value is None:
            raise RoboFlow4DError("the gripper is not in view")
        return self.plan_value


def test_each_plan_is_compared_with_the_reference_for_the_same_points_and_left_unchanged():
    planner = RandomPlanner()
    planner.reseed(2)
    expected = planner.plan([])
    reference = expected[:, :, :, :] + np.array([0.0, 0.03, 0.04], np.float32)  # 5 cm off everywhere
    referenced = ReferencedPlanner(RandomPlanner(), FixedReference(reference))
    referenced.reseed(2)
    np.testing.assert_array_equal(referenced.plan([]), expected)
    assert referenced.reference.seen[0] is referenced.planner.last_query_points
    [error] = referenced.take_errors()
    # the plan lies 5 cm from its reference, (0, -3, -4) cm: "along" is that offset's part along the travel
    travel = reference[0, :, -1].mean(0) - reference[0, :, 0].mean(0)
    along = float(np.array([0.0, -0.03, -0.04]) @ travel / np.linalg.norm(travel))
    assert error == {"horizon_l2": pytest.approx(0.05, abs=1e-5), "goal_error": pytest.approx(0.05, abs=1e-5),
                     "goal_offset": pytest.approx([0.0, -0.03, -0.04], abs=1e-5),
                     "goal_along": pytest.approx(along, abs=1e-5), "atomic_task": 1}
    assert referenced.take_errors() == []


def test_a_plan_error_says_whether_the_robot_held_what_the_expert_held_where_the_oracle_knows():
    referenced = ReferencedPlanner(RandomPlanner(), FixedReference(np.zeros((1, 5, 4, 3), np.float32)))
    referenced.reseed(0)
    referenced.plan([])
    assert "grasp_agrees" not in referenced.take_errors()[0]  # not known (frames without grasp flags)
    referenced.reference.last_grasp_agrees = False
    referenced.plan([])
    assert referenced.take_errors()[0]["grasp_agrees"] is False


def test_a_plan_without_points_or_without_a_reference_is_not_measured_but_still_used():
    planner = RandomPlanner()
    referenced = ReferencedPlanner(planner, FixedReference(None))
    assert referenced.plan([]).shape == planner.shape and referenced.take_errors() == []
    referenced = ReferencedPlanner(planner, FixedReference(np.zeros(planner.shape, np.float32)))
    planner.last_query_points = None
    referenced.plan([])
    assert referenced.take_errors() == [] and referenced.reference.seen == []


def test_goal_error_is_the_centroids_distance_and_never_above_the_mean_point_error():
    rng = np.random.default_rng(0)
    plan, reference = rng.normal(size=(2, 8, 4, 3))
    errors = plan_errors(plan, reference)
    assert errors["goal_error"] <= errors["horizon_l2"]
    assert errors["goal_error"] == pytest.approx(np.linalg.norm(plan[:, -1].mean(0) - reference[:, -1].mean(0)),
                                                 abs=1e-5)


def test_the_goal_offset_says_whether_a_plan_falls_short_of_its_reference_or_overshoots():
    reference = np.zeros((3, 4, 3))
    reference[:, :, 2] = np.linspace(0.0, 0.2, 4)  # straight up, 20 cm
    short = reference.copy()
    short[:, -1, 2] = 0.15
    short[:, -1, 0] = 0.02  # 5 cm short and 2 cm aside
    errors = plan_errors(short, reference)
    assert errors["goal_along"] == pytest.approx(-0.05, abs=1e-5)
    assert errors["goal_offset"] == pytest.approx([0.02, 0.0, -0.05], abs=1e-5)
    assert plan_errors(reference + [0, 0, 0.01], reference)["goal_along"] == pytest.approx(0.01, abs=1e-5)


def test_systematic_errors_keep_their_mean_vector_and_random_ones_lose_it():
    rng = np.random.default_rng(0)
    random = [{"horizon_l2": 0.03, "goal_error": 0.03, "atomic_task": 0,
               "goal_offset": list(0.03 * v / np.linalg.norm(v))} for v in rng.normal(size=(400, 3))]
    systematic = [{**p, "atomic_task": 1, "goal_offset": [0.0, 0.0, -0.03]} for p in random]
    summary = summarise_plan_errors([{"plan_errors": random + systematic}])
    assert summary["0"]["goal_bias"]["length"] < 0.005  # a mean of random directions is near zero
    assert summary["1"]["goal_bias"] == {"vector": [0.0, 0.0, -0.03], "length": 0.03}


def test_plan_errors_are_summarised_over_all_plans_and_per_atomic_task():
    episodes = [{"plan_errors": [{"horizon_l2": 0.01, "goal_error": 0.01, "atomic_task": 0},
                                 {"horizon_l2": 0.05, "goal_error": 0.03, "atomic_task": 1}]},
                {"plan_errors": [{"horizon_l2": 0.03, "goal_error": 0.02, "atomic_task": 0}]}]
    summary = summarise_plan_errors(episodes)
    assert summary["all"]["plans"] == 3 and summary["all"]["horizon_l2"]["median"] == pytest.approx(0.03)
    assert summary["0"]["plans"] == 2 and summary["0"]["goal_error"]["mean"] == pytest.approx(0.015)
    assert summary["1"]["horizon_l2"]["median"] == pytest.approx(0.05)
    assert summarise_plan_errors([{"plan_errors": []}]) == {}
    assert "matched" not in summary  # no scene offsets recorded


def test_the_summary_also_gives_the_plans_whose_reference_holds():
    plans = [{"horizon_l2": 0.01, "goal_error": 0.01, "atomic_task": 0, "grasp_agrees": True},
             {"horizon_l2": 0.30, "goal_error": 0.25, "atomic_task": 1, "grasp_agrees": False},  # a failed grasp
             {"horizon_l2": 0.04, "goal_error": 0.03, "atomic_task": 1, "grasp_agrees": True}]
    summary = summarise_plan_errors([{"plan_errors": plans}])
    assert summary["1"]["plans"] == 2 and summary["1"]["goal_error"]["median"] == pytest.approx(0.14)
    matched = summary["matched"]
    assert matched["all"]["plans"] == 2 and matched["1"]["plans"] == 1
    assert matched["1"]["goal_error"]["median"] == pytest.approx(0.03)


def test_eval_refuses_an_offset_without_a_planner_and_plan_error_without_a_world_model(tmp_path):
    from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
    from roboflow4d.loop.config import LoopConfig

    args = {"episodes": 1, "seed": 0, "loop": LoopConfig(), "out": tmp_path / "r.json"}
    with pytest.raises(RoboFlow4DError, match="--plan-offset moves a planner's plans: give --planner"):
        evaluate_closed_loop("PushCube-v1", tmp_path, None, plan_offset=0.02, **args)
    with pytest.raises(RoboFlow4DError, match="--plan-offset is a length in metres"):
        evaluate_closed_loop("PushCube-v1", tmp_path, "oracle", plan_offset=-1.0, **args)
    for planner in (None, "oracle"):
        with pytest.raises(RoboFlow4DError, match="--plan-error compares a world model's plans"):
            evaluate_closed_loop("PushCube-v1", tmp_path, planner, plan_error=True, **args)
    assert not (tmp_path / "r.json").exists()


def test_eval_results_of_other_weights_at_the_same_path_are_refused_not_mixed(tmp_path):
    from roboflow4d.evaluate.closed_loop import EvalJob, _finished_episodes, _write_results
    from roboflow4d.loop.config import LoopConfig

    policy = tmp_path / "policy" / "model"
    policy.mkdir(parents=True)
    (policy / "policy_config.json").write_text("{}")
    (policy / "policy.safetensors").write_bytes(b"first weights")
    first = EvalJob("PushCube-v1", str(policy.parent), None, LoopConfig(), 1000,
                    weights=EvalJob.weights_of(str(policy.parent), None))
    out = tmp_path / "r.json"
    _write_results(out, first.meta(), {1000: {"seed": 1000, "success": True, "faults": {}, "fallbacks": {},
                                              "steps": 5, "seconds": 1.0, "steps_to_success": 5,
                                              "seconds_to_success": 1.0, "planner_latency": [],
                                              "policy_latency": [], "planner_calls": 0}})
    assert set(_finished_episodes(out, first.meta())) == {1000}  # the same weights: resumed
    (policy / "policy.safetensors").write_bytes(b"retrained weights")
    second = EvalJob("PushCube-v1", str(policy.parent), None, LoopConfig(), 1000,
                     weights=EvalJob.weights_of(str(policy.parent), None))
    with pytest.raises(RoboFlow4DError, match=r"r.json holds results of other settings \(weights_sha256 "):
        _finished_episodes(out, second.meta())
    out.write_text(out.read_text()[:40])  # a results file cut short
    with pytest.raises(RoboFlow4DError, match="is not a results file .*Move it away or give another --out"):
        _finished_episodes(out, first.meta())


def test_the_in_loop_error_rung_draws_its_lengths_from_an_eval_with_plan_errors(tmp_path):
    import json

    from roboflow4d.evaluate.closed_loop import EvalJob
    from roboflow4d.loop.config import LoopConfig
    from roboflow4d.loop.ladder import in_loop_goal_errors

    results = tmp_path / "model.json"
    results.write_text(json.dumps({"episodes": [
        {"seed": 1000, "plan_errors": [{"goal_error": 0.02, "horizon_l2": 0.03, "atomic_task": 0},
                                       {"goal_error": 0.05, "horizon_l2": 0.06, "atomic_task": 1}]},
        {"seed": 1001, "plan_errors": [{"goal_error": 0.01, "horizon_l2": 0.01, "atomic_task": 0}]}]}))
    assert in_loop_goal_errors(results) == ((0, (0.02, 0.01)), (1, (0.05,)))
    meta = EvalJob("PickCube-v1", "p", "oracle", LoopConfig(), 1000, plan_offset=in_loop_goal_errors(results),
                   plan_offset_from=str(results)).meta()["plan_offset"]
    assert meta["lengths"] == 3 and meta["median"] == 0.02 and meta["from"] == str(results)
    assert meta["per_atomic_task"] == {"0": {"lengths": 2, "median": 0.015}, "1": {"lengths": 1, "median": 0.05}}
    assert len(meta["sha256"]) == 64  # other errors, another digest: results never mix
    without = tmp_path / "base.json"
    without.write_text(json.dumps({"episodes": [{"seed": 1000}]}))
    with pytest.raises(RoboFlow4DError, match="holds no plan errors: run its eval with --plan-error"):
        in_loop_goal_errors(without)
    (tmp_path / "cut.json").write_text('{"episodes": [')
    with pytest.raises(RoboFlow4DError, match="is not an eval results file"):
        in_loop_goal_errors(tmp_path / "cut.json")


def test_the_in_loop_error_rung_draws_only_from_plans_whose_reference_holds_where_that_is_recorded(tmp_path):
    import json

    from roboflow4d.loop.ladder import in_loop_goal_errors

    results = tmp_path / "model.json"
    plans = [{"goal_error": 0.02, "horizon_l2": 0.03, "atomic_task": 0, "grasp_agrees": True},
             {"goal_error": 0.25, "horizon_l2": 0.3, "atomic_task": 1, "grasp_agrees": False}]
    results.write_text(json.dumps({"episodes": [{"seed": 1000, "plan_errors": plans}]}))
    assert in_loop_goal_errors(results) == ((0, (0.02,)),)
    results.write_text(json.dumps({"episodes": [{"seed": 1000, "plan_errors": plans[1:]}]}))
    with pytest.raises(RoboFlow4DError, match="no plan's oracle reference holds"):
        in_loop_goal_errors(results)


def test_each_plan_of_the_in_loop_rung_draws_its_length_from_its_own_atomic_tasks_errors():
    class Segmented(RandomPlanner):
        def plan(self, history):
            self.last_segment = len(history) % 2  # the atomic task the "oracle" cut this plan from
            return super().plan(history)

    base, wrapped = Segmented(), OffsetPlanner(Segmented(), ((0, (0.01,)), (1, (0.05, 0.05))))
    base.reseed(3)
    wrapped.reseed(3)
    for history in ([], [1], [1, 2], [1]):
        shift = (wrapped.plan(history) - base.plan(history))[0, 0, -1]
        assert np.linalg.norm(shift) == pytest.approx(0.05 if len(history) % 2 else 0.01, abs=1e-6)
    fallback = OffsetPlanner(Segmented(), ((1, (0.05,)),))  # task 0 has no errors of its own: all of them
    assert np.linalg.norm((fallback.plan([]) - Segmented().plan([]))[0, 0, -1]) == pytest.approx(0.05, abs=1e-6)


def test_the_oracles_grasp_agreement_compares_the_tasks_grasp_flags_with_the_experts_frame():
    from roboflow4d.loop.oracle import ExpertReplay, OraclePlanner

    oracle = OraclePlanner.__new__(OraclePlanner)  # no simulator: only the comparison
    grasps = np.array([[False], [True], [True]])  # the expert grasps at frame 1
    oracle.expert = ExpertReplay(np.zeros((3, 1, 4, 4)), np.zeros((3, 3)), np.zeros(3), [(0, 2)], grasps)
    missed = {"grasp_flags": np.array([False])}  # the gripper closed on nothing
    assert oracle.grasp_agrees(missed, 0) is True and oracle.grasp_agrees(missed, 2) is False
    assert oracle.grasp_agrees({"grasp_flags": np.array([True])}, 2) is True
    assert oracle.grasp_agrees({}, 2) is None
    with pytest.raises(RoboFlow4DError, match="2 grasp flags, the expert's replay 1"):
        oracle.grasp_agrees({"grasp_flags": np.array([True, False])}, 0)


def test_the_given_goal_planner_gives_the_world_model_the_references_goal_for_the_same_points():
    import torch

    from roboflow4d.loop.adapters import WorldModelPlanner
    from roboflow4d.loop.ladder import GivenGoalPlanner
    from roboflow4d.model.plan_request import LocalPlanner

    class GoalModel:
        """Plans that end at the goal it is given (or at the origin for its own reading)."""

        config = type("C", (), {"history": 1, "history_first_frame": False, "num_points": 5, "num_keyframes": 4,
                                "uses_camera": False, "image_size": 16})()

        def __init__(self):
            self.goals, self.snaps = [], []

        def plan(self, images, instructions, uv, *, num_samples, steps, generator, camera, goal=None, snap=False):
            self.goals.append(None if goal is None else goal.clone())
            self.snaps.append(snap)
            end = torch.zeros(3) if goal is None else goal[0]
            return end.expand(1, num_samples, 5, 4, 3).clone()

    model = GoalModel()
    world = WorldModelPlanner(LocalPlanner(model), "pick", np.array([1]))
    world.query_points = lambda frame: np.full((5, 2), 3.0, np.float32)
    reference = np.zeros((1, 5, 4, 3), np.float32)
    reference[0, :, -1] = [[0.1, 0.2, 0.3]] * 4 + [[0.6, 0.2, 0.3]]  # centroid (0.2, 0.2, 0.3)
    given = GivenGoalPlanner(world, FixedReference(reference))
    given.reseed(0)
    frame = {"rgb": np.zeros((16, 16, 3), np.uint8)}
    plans = given.plan([frame])
    np.testing.assert_allclose(model.goals[0].numpy(), [[0.2, 0.2, 0.3]], atol=1e-6)
    np.testing.assert_allclose(plans[0, 0, -1], [0.2, 0.2, 0.3], atol=1e-6)
    assert given.reference.seen[0] is given.last_query_points  # the reference saw the model's own points
    given.reference.plan_value = None  # no reference from this frame: the model's own reading
    given.plan([frame])
    assert model.goals[1] is None
    assert model.snaps == [False, False]
    snapped = GivenGoalPlanner(world, FixedReference(reference), snap=True)
    snapped.reseed(0)
    snapped.plan([frame])
    np.testing.assert_allclose(model.goals[2].numpy(), [[0.2, 0.2, 0.3]], atol=1e-6)
    assert model.snaps[2] is True  # snapped onto the goal it was given


def test_a_snapping_loop_planner_asks_the_model_to_snap_onto_its_own_reading():
    from roboflow4d.loop.adapters import WorldModelPlanner

    class Backend:
        spec = type("S", (), {"history": 1, "first_frame": False, "num_points": 3, "uses_camera": False})()

        def __init__(self):
            self.calls = []

        def plan(self, request, goal=None, snap=False):
            self.calls.append((goal, snap))
            return np.ones((1, 3, 4, 3), np.float32)

    for snap in (False, True):
        world = WorldModelPlanner(Backend(), "pick", np.array([1]), snap=snap)
        world.query_points = lambda frame: np.full((3, 2), 3.0, np.float32)
        world.plan([{"rgb": np.zeros((16, 16, 3), np.uint8)}])
        assert world.backend.calls == [(None, snap)]  # with snap: the model's own reading, snapped onto


@pytest.mark.parametrize("option", ["--given-goal", "--snap-goal"])
def test_eval_refuses_a_goal_option_for_a_planner_that_reads_none(tmp_path, option):
    from roboflow4d.evaluate.closed_loop import _check_goal_model

    with pytest.raises(RoboFlow4DError, match=f"{option} changes the goal of a world model in this process"):
        _check_goal_model("oracle", option)
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "config.json").write_text('{"model": {"goal": null}}')
    (folder / "model.safetensors").write_bytes(b"")
    with pytest.raises(RoboFlow4DError, match=f"{option} works on a goal reading: .* reads no goal"):
        _check_goal_model(folder, option)
