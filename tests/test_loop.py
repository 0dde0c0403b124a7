"""The closed loop with test doubles: when it plans, async safety, planner faults, determinism."""

import threading
import time

import numpy as np
import pytest

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.loop.config import LoopConfig
from roboflow4d.loop.runner import ClosedLoop, PlanSlot, plan_spread

N, K = 4, 5


class LineEnv:
    """A point 'gripper' that moves by the action's first three numbers; success when x >= goal."""

    def __init__(self, goal=1.0):
        self.goal = goal

    def reset(self, seed):
        self.pos = np.zeros(3)
        self.t = 0
        return {"pos": self.pos.copy(), "t": 0}

    def step(self, action):
        self.pos = self.pos + action[:3]
        self.t += 1
        return {"pos": self.pos.copy(), "t": self.t}, bool(self.pos[0] >= self.goal)

    def tcp_position(self, obs):
        return obs["pos"]


def line_plan(start, length):
    """N points moving from ``start`` by ``length`` along x over K keyframes."""
    k = np.linspace(0, 1, K)[None, :, None]
    return np.broadcast_to(start + np.array([length, 0, 0]) * k, (N, K, 3)).copy()


class RecordingPlanner:
    history = 1

    def __init__(self, length=0.5, delay=0.0):
        self.length, self.delay = length, delay
        self.calls = []  # the step (obs["t"]) each call was made at

    def plan(self, history):
        self.calls.append(history[-1]["t"])
        if self.delay:
            time.sleep(self.delay)
        return line_plan(history[-1]["pos"], self.length)[None]


class StepExecutor:
    """Moves 0.1 along x per step, gripper open (+1); records the plan it was given for each chunk."""

    obs_horizon = 2

    def __init__(self, chunk=4, gripper=None):
        self.chunk, self.gripper = chunk, gripper or (lambda t: 1.0)
        self.seen = []

    def act(self, history, plan):
        self.seen.append(None if plan is None else plan.copy())
        t = history[-1]["t"]
        return np.array([[0.1, 0, 0, self.gripper(t + i)] for i in range(self.chunk)])


def run(config, planner=None, executor=None, env=None, seed=0):
    executor = executor or StepExecutor()
    loop = ClosedLoop(executor, planner, config)
    return loop.run(env or LineEnv(goal=10.0), seed), executor


def test_every_r_steps_the_loop_plans_exactly_every_r_steps():
    for r in (1, 2, 4):
        planner = RecordingPlanner()
        result, _ = run(LoopConfig(replan="every", replan_every=r, max_steps=12), planner)
        assert planner.calls == list(range(0, 12, r)), r
        assert result.planner_calls == len(planner.calls) and result.steps == 12


def test_atomic_replans_when_the_gripper_command_changes_and_at_the_cap():
    planner = RecordingPlanner(length=5.0)  # a far goal: never reached in this test
    executor = StepExecutor(gripper=lambda t: 1.0 if t < 6 else -1.0)  # closes at step 6
    result, _ = run(LoopConfig(replan="atomic", max_steps_per_plan=10, max_steps=20), planner, executor)
    # the action of step 6 (the 7th) closes the gripper -> a plan at t=7; then the cap 10 steps later
    assert planner.calls == [0, 7, 17]
    assert result.replans == {"start": 1, "gripper": 1, "cap": 1}


def test_a_gripper_flicker_ends_the_atomic_task_only_when_the_new_sign_holds():
    # closes for one step at 3 (a flicker), then for good from step 8
    executor = StepExecutor(gripper=lambda t: -1.0 if t == 3 or t >= 8 else 1.0)
    config = LoopConfig(replan="atomic", max_steps_per_plan=50, max_steps=16)
    planner = RecordingPlanner(length=5.0)
    result, _ = run(config, planner, executor)
    assert planner.calls == [0, 4, 9] and result.replans["gripper"] == 2  # the flicker fired a plan of its own
    planner = RecordingPlanner(length=5.0)
    executor = StepExecutor(gripper=lambda t: -1.0 if t == 3 or t >= 8 else 1.0)
    result, _ = run(LoopConfig(**{**config.__dict__, "gripper_debounce": 3}), planner, executor)
    assert planner.calls == [0, 11] and result.replans == {"start": 1, "gripper": 1}  # steps 8, 9, 10 closed
    with pytest.raises(RoboFlow4DError, match="gripper_debounce must be >= 1"):
        LoopConfig(gripper_debounce=0)


def test_atomic_replans_when_the_gripper_reaches_the_plans_goal():
    planner = RecordingPlanner(length=0.5)  # the goal is 0.5 ahead: five steps of 0.1
    result, _ = run(LoopConfig(replan="atomic", goal_tolerance=0.05, max_steps=12), planner)
    assert planner.calls == [0, 5, 10]
    assert result.replans == {"start": 1, "goal": 2}


def test_a_new_plan_replaces_the_rest_of_the_chunk_at_once():
    planner = RecordingPlanner()
    executor = StepExecutor(chunk=8)
    result, _ = run(LoopConfig(replan="every", replan_every=3, max_steps=9), planner, executor)
    assert len(executor.seen) == 3  # steps 0, 3, 6: each new plan asks for a new chunk
    assert result.plan_steps == [3, 6]


def test_counting_r_in_chunks_plans_only_when_a_chunk_is_used_up():
    for r, chunk in ((1, 4), (2, 4), (1, 3)):
        planner = RecordingPlanner()
        executor = StepExecutor(chunk=chunk)
        result, _ = run(LoopConfig(replan="every", replan_every=r, replan_unit="chunk", max_steps=12), planner,
                        executor)
        assert planner.calls == list(range(0, 12, r * chunk)), (r, chunk)
        # every chunk is executed whole: one policy call per chunk, none cut short by a new plan
        assert len(executor.seen) == 12 // chunk, (r, chunk)


def test_replan_unit_is_validated():
    with pytest.raises(RoboFlow4DError, match="replan_unit must be 'step' or 'chunk'"):
        LoopConfig(replan_unit="chunks")


def test_without_a_planner_the_executor_acts_alone():
    result, executor = run(LoopConfig(max_steps=6))
    assert result.planner_calls == 0 and all(p is None for p in executor.seen)


def test_success_ends_the_episode_and_is_timed():
    result, _ = run(LoopConfig(max_steps=50), RecordingPlanner(), env=LineEnv(goal=0.95))
    assert result.success and result.steps_to_success == 10 and result.steps == 10
    assert result.seconds_to_success is not None and result.seconds_to_success <= result.seconds


class FaultyPlanner(RecordingPlanner):
    def __init__(self, faults, hang=0.5):
        super().__init__()
        self.faults, self.hang = faults, hang

    def plan(self, history):
        n = len(self.calls)
        good = super().plan(history)
        fault = self.faults.get(n)
        if fault == "raise":
            raise RuntimeError("planner crashed")
        if fault == "hang":
            time.sleep(self.hang)
        if fault == "nan":
            good[0, 0, 0, 0] = np.nan
        if fault == "spread":
            good = np.concatenate([good, good + 1.0])
        return good


@pytest.mark.parametrize("fault,counted", [("raise", "error"), ("hang", "timeout"), ("nan", "invalid"),
                                           ("spread", "uncertain")])
@pytest.mark.parametrize("fallback", ["last_plan", "no_plan"])
def test_each_planner_fault_leads_to_the_fallback_and_the_episode_goes_on(fault, counted, fallback):
    planner = FaultyPlanner({1: fault})
    config = LoopConfig(replan="every", replan_every=3, max_steps=9, planner_timeout=0.2, fallback=fallback,
                        max_plan_spread=0.1)
    result, executor = run(config, planner)
    assert result.steps == 9  # the episode went on
    assert result.faults[counted] == 1 and sum(result.faults.values()) == 1
    assert result.fallbacks[fallback] == 1
    chunk_after_fault = executor.seen[1]
    if fallback == "last_plan":
        np.testing.assert_array_equal(chunk_after_fault, executor.seen[0])  # the first plan, kept
    else:
        assert chunk_after_fault is None
    assert executor.seen[-1] is not None  # the next good plan is used again


def test_an_interrupted_episode_waits_for_the_planner_call_in_flight_before_it_unwinds():
    """Ctrl-C or SIGTERM while the loop waits for a plan: the planner's thread is let finish first, since a
    process that ends while that thread is inside the model aborts."""
    import os
    import signal

    finished = []

    class SlowPlanner(RecordingPlanner):
        def plan(self, history):
            out = super().plan(history)
            finished.append(time.monotonic())
            return out

    # a real SIGINT, while the first plan is computed: it wakes the loop's wait at once. Python's own handler,
    # set here: a suite started in the background (`make test &`) inherits SIGINT ignored
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            run(LoopConfig(replan="every", replan_every=4, max_steps=8, planner_timeout=5.0), SlowPlanner(delay=0.6))
    finally:
        timer.join()
        signal.signal(signal.SIGINT, previous)
    assert len(finished) == 1  # the call ended before run() let the interruption through


def test_a_fault_on_the_first_plan_falls_back_to_no_plan():
    result, executor = run(LoopConfig(replan="every", replan_every=4, max_steps=4), FaultyPlanner({0: "raise"}))
    assert result.fallbacks == {"last_plan": 0, "no_plan": 1} and executor.seen[0] is None


def test_async_mode_acts_on_the_previous_plan_while_the_next_is_computed():
    """Every plan after the first is held back until the loop has taken 8 steps: only a loop that acts while
    a plan is computed gets there (a loop that waits would time out), and the replans due meanwhile are
    skipped, not queued. No clock decides it: the gate is the loop's own step count."""
    release = threading.Event()

    class GatedPlanner(RecordingPlanner):
        def __init__(self):
            super().__init__()
            self.started = []  # the step each call began at, before any wait

        def plan(self, history):
            self.started.append(history[-1]["t"])
            if len(self.started) > 1:
                release.wait(5.0)
            return super().plan(history)

    class GatingEnv(LineEnv):
        def step(self, action):
            obs, success = super().step(action)
            if self.t == 8:
                release.set()
            return obs, success

    planner = GatedPlanner()
    config = LoopConfig(mode="async", replan="every", replan_every=2, max_steps=12)
    result, executor = run(config, planner, env=GatingEnv(goal=10.0))
    # the second plan began at step 2 and was held until step 8: the loop went on acting meanwhile, and the
    # replans due at steps 4 and 6 were skipped (a waiting loop would have timed out at step 2)
    assert planner.started[:2] == [0, 2] and release.is_set()
    assert result.steps == 12 and sum(result.faults.values()) == 0
    assert 4 not in planner.started and 6 not in planner.started and len(planner.started) <= 4


def test_async_mode_never_lets_the_policy_read_a_half_written_plan():
    """The planner writes its answer into one buffer it reuses, slowly; every plan the executor sees must be
    a single version, never a mix of two."""

    class ScribblingPlanner:
        history = 1

        def __init__(self):
            self.buffer = np.zeros((1, N, K, 3))
            self.version = 0

        def plan(self, history):
            self.version += 1
            for i in range(N):  # half-written while this loop runs
                self.buffer[0, i] = self.version
                time.sleep(0.002)
            return self.buffer  # the same array every time: it will be overwritten by the next call

    class SlowEnv(LineEnv):
        def step(self, action):
            time.sleep(0.003)
            return super().step(action)

    executor = StepExecutor(chunk=1)
    config = LoopConfig(mode="async", replan="every", replan_every=1, max_steps=40)
    run(config, ScribblingPlanner(), executor, env=SlowEnv(goal=100.0))
    seen = [p for p in executor.seen if p is not None]
    assert len({float(p[0, 0, 0]) for p in seen}) > 2  # several versions were in use
    for plan in seen:
        assert np.unique(plan).size == 1, "a plan mixing two versions reached the policy"


def test_the_plan_slot_publishes_read_only_copies():
    slot = PlanSlot()
    source = np.ones((N, K, 3))
    slot.publish(source)
    source[:] = 5
    plan, version = slot.read()
    assert version == 1 and (plan == 1).all() and not plan.flags.writeable
    threads = [threading.Thread(target=slot.publish, args=(np.full((N, K, 3), i),)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    plan, version = slot.read()
    assert version == 9 and np.unique(plan).size == 1


def test_the_loop_is_deterministic_for_a_fixed_seed_in_sync_mode():
    config = LoopConfig(replan="every", replan_every=3, max_steps=9)
    a, ea = run(config, RecordingPlanner())
    b, eb = run(config, RecordingPlanner())
    strip = {"seconds", "seconds_to_success", "planner_latency", "policy_latency"}
    assert {k: v for k, v in a.to_dict().items() if k not in strip} == \
        {k: v for k, v in b.to_dict().items() if k not in strip}
    for pa, pb in zip(ea.seen, eb.seen, strict=True):
        np.testing.assert_array_equal(pa, pb)


def test_plan_spread_is_zero_for_one_sample_and_measures_disagreement():
    one = line_plan(np.zeros(3), 1.0)[None]
    assert plan_spread(one) == 0.0
    two = np.concatenate([one, one + np.array([0.2, 0, 0])])
    assert plan_spread(two) == pytest.approx(0.1)


def test_bad_loop_settings_are_refused_with_the_option_named():
    with pytest.raises(RoboFlow4DError, match="replan must be"):
        LoopConfig(replan="sometimes")
    with pytest.raises(RoboFlow4DError, match="replan_every must be >= 1"):
        LoopConfig(replan_every=0)


def test_oracle_remaining_segment_moves_on_near_a_segment_goal():
    from roboflow4d.loop.oracle import ExpertReplay

    n = 31
    expert = ExpertReplay(np.zeros((n, 3, 4, 4)), np.zeros((n, 3)), np.zeros(n), [(0, 10), (10, 30)])
    assert expert.remaining_segment(4) == (4, 10)
    assert expert.remaining_segment(8) == (10, 30)  # 2 frames left of the reach: plan the next task
    assert expert.remaining_segment(29) == (29, 30)  # the last task has no next one
    expert.tcp = np.linspace([0, 0, 0], [0.3, 0, 0], n)
    assert expert.match(np.array([0.101, 0, 0]), 0.0) == 10


class LazyObs(dict):
    """A frame whose image only exists once it is materialised, recording on which thread that happened."""

    def materialise(self):
        self["image"] = threading.current_thread().name
        return dict(self)


class LazyLineEnv(LineEnv):
    def reset(self, seed):
        return LazyObs(super().reset(seed))

    def step(self, action):
        obs, success = super().step(action)
        return LazyObs(obs), success


class ImageReadingPlanner(RecordingPlanner):
    history = 2

    def plan(self, history):
        self.rendered_on = [frame["image"] for frame in history[-self.history:]]  # KeyError if not rendered
        return super().plan(history)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_lazy_frames_are_rendered_on_the_loop_thread_before_the_planner_reads_them(mode):
    planner = ImageReadingPlanner()
    result = ClosedLoop(StepExecutor(), planner, LoopConfig(replan="every", replan_every=3, mode=mode,
                                                            max_steps=9)).run(LazyLineEnv(goal=100), seed=0)
    assert result.faults["error"] == 0, result.errors
    assert set(planner.rendered_on) == {threading.main_thread().name}
    assert result.planner_calls >= (3 if mode == "sync" else 2)  # async skips requests while one is running


def test_eval_refuses_a_worker_count_below_one_and_no_episodes(tmp_path):
    from roboflow4d.evaluate.closed_loop import evaluate_closed_loop

    with pytest.raises(RoboFlow4DError, match="workers must be >= 1, got 0"):
        evaluate_closed_loop("PushCube-v1", tmp_path, None, episodes=1, seed=0, loop=LoopConfig(),
                             out=tmp_path / "r.json", workers=0)
    with pytest.raises(RoboFlow4DError, match="--episodes must be at least 1, got 0"):
        evaluate_closed_loop("PushCube-v1", tmp_path, None, episodes=0, seed=0, loop=LoopConfig(),
                             out=tmp_path / "r.json")
    assert not (tmp_path / "r.json").exists()  # nothing written


def test_the_tasks_progress_flags_are_kept_per_episode_and_counted():
    from roboflow4d.evaluate.closed_loop import summarise

    class FlagEnv(LineEnv):
        def milestones(self):
            return {"is_grasped": bool(self.pos[0] > 0.3), "is_obj_placed": False}

    result, _ = run(LoopConfig(max_steps=5), env=FlagEnv(goal=10.0))
    assert result.milestones == {"is_grasped": True, "is_obj_placed": False}
    short, _ = run(LoopConfig(max_steps=2), env=FlagEnv(goal=10.0))
    plain, _ = run(LoopConfig(max_steps=2))  # an env without flags reports none
    assert short.milestones == {"is_grasped": False, "is_obj_placed": False} and plain.milestones == {}
    counts = summarise([result.to_dict(), short.to_dict()])["milestones"]
    assert counts == {"is_grasped": 1, "is_obj_placed": 0}
    assert summarise([result.to_dict(), plain.to_dict()])["milestones"] == {}


def test_the_simulator_backend_is_checked_and_recorded_only_where_it_is_not_the_cpu(tmp_path, capsys):
    import torch

    from roboflow4d.cli import main
    from roboflow4d.envs.maniskill import resolve_sim_backend
    from roboflow4d.evaluate.closed_loop import EvalJob

    job = EvalJob("PushCube-v1", "policy", None, LoopConfig(), 1000)
    assert "sim_backend" not in job.meta()  # as in results files written before the option: still resumable
    assert EvalJob("PushCube-v1", "policy", None, LoopConfig(), 1000, sim_backend="gpu").meta()["sim_backend"] == "gpu"
    with pytest.raises(RoboFlow4DError, match="auto, cpu or gpu"):
        resolve_sim_backend("cuda")
    if torch.cuda.is_available():
        assert resolve_sim_backend("auto") == "gpu"
        return
    assert resolve_sim_backend("auto") == "cpu"
    code = main(["eval", "--env", "PushCube-v1", "--policy", str(tmp_path), "--episodes", "1", "--sim-backend", "gpu",
                 "--out", str(tmp_path / "r.json")])
    assert code == 2 and "needs a CUDA GPU and none is visible" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


class FirstFramePlanner(RecordingPlanner):
    """A planner trained on make-flows --first-frame: it records the steps of the frames it is given."""

    history, first_frame = 2, True

    def plan(self, history):
        self.calls.append([obs["t"] for obs in history])
        return line_plan(history[-1]["pos"], self.length)[None]


def test_a_first_frame_planner_gets_the_episodes_first_observation_before_the_recent_ones():
    from roboflow4d.model.planning import model_history

    planner = FirstFramePlanner()
    run(LoopConfig(replan="every", replan_every=4, max_steps=12), planner)
    assert [calls[0] for calls in planner.calls] == [0, 0, 0]  # the first observation, long after the deque's
    assert [calls[-1] for calls in planner.calls] == [0, 4, 8]
    assert [model_history(calls, 2, True) for calls in planner.calls] == [[0, 0], [0, 4], [0, 8]]
