"""Observe -> plan -> execute, with a planner that may be slow, hang, fail or be unsure.

The loop is written against three small interfaces so that it runs the same on a simulator, a robot or a
test double:

- an environment: ``reset(seed) -> obs``, ``step(action) -> (obs, success)``, ``tcp_position(obs) -> (3,)``;
- a planner: ``plan(history) -> (S, N, K, 3)`` plans in metres (S samples) from the recent observations
  (a planner whose ``first_frame`` is true gets the episode's first observation before them);
- an executor: ``act(history, plan or None) -> (H, A)`` an action chunk.

The planner runs in its own thread in both modes, so that a call that hangs past ``planner_timeout`` can be
given up on (the thread is left to finish on its own; its late answer is dropped). In ``sync`` mode the
executor waits for each plan; in ``async`` mode it keeps acting on the current plan while the next one is
computed from the observation of the moment the replan was asked for. Either way the first plan of an
episode is waited for: the robot has not moved yet. Plans reach the executor through a :class:`PlanSlot`:
whole, read-only, swapped under a lock, so a half-written plan can never be read. A new plan makes the
executor drop the rest of its chunk and act on the new plan at once.

Faults (the planner raised, timed out, returned non-finite values, or, with several samples, samples that
spread more than ``max_plan_spread`` at the goal) never stop the episode: the loop keeps the last valid plan
(``fallback="last_plan"``, while there is one) or acts without a plan (``"no_plan"``), and counts both.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from roboflow4d.loop.config import LoopConfig

FAULTS = ("error", "timeout", "invalid", "uncertain")


class LoopEnv(Protocol):
    def reset(self, seed: int) -> Any: ...
    def step(self, action: np.ndarray) -> tuple[Any, bool]: ...
    def tcp_position(self, obs: Any) -> np.ndarray: ...


class Planner(Protocol):
    def plan(self, history: list) -> np.ndarray: ...


class Executor(Protocol):
    obs_horizon: int

    def act(self, history: list, plan: np.ndarray | None) -> np.ndarray: ...


class PlanSlot:
    """The current plan: published whole (a read-only copy) and read whole, under a lock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._plan: np.ndarray | None = None
        self._version = 0

    def publish(self, plan: np.ndarray | None) -> None:
        frozen = None
        if plan is not None:
            frozen = np.array(plan, dtype=np.float32, copy=True)
            frozen.setflags(write=False)
        with self._lock:
            self._plan, self._version = frozen, self._version + 1

    def read(self) -> tuple[np.ndarray | None, int]:
        with self._lock:
            return self._plan, self._version


class _PlannerCall:
    """One planner call on a daemon thread; ``result`` is ``(plans, None)`` or ``(None, exception)``."""

    def __init__(self, planner: Planner, history: list, clock) -> None:
        self.done = threading.Event()
        self.result: tuple[np.ndarray | None, BaseException | None] = (None, None)
        self.started = clock()
        self.seconds = float("nan")
        self._clock = clock

        def run():
            try:
                self.result = (np.asarray(planner.plan(history)), None)
            except Exception as err:  # a failing planner is a counted fault, never a crash of the loop
                self.result = (None, err)
            self.seconds = self._clock() - self.started
            self.done.set()

        threading.Thread(target=run, daemon=True, name="roboflow4d-planner").start()


def _materialise(frames: list) -> None:
    """Render the frames that render on demand (LIBERO's), so that what reads them next does not."""
    for frame in frames:
        if hasattr(frame, "materialise"):
            frame.materialise()


def plan_spread(plans: np.ndarray) -> float:
    """Mean over points of the samples' standard deviation (as a 3D distance) at the last keyframe."""
    if plans.shape[0] < 2:
        return 0.0
    return float(np.linalg.norm(plans[:, :, -1].std(0), axis=-1).mean())


def predicted_displacement(plan: np.ndarray) -> np.ndarray:
    """Where the plan moves the gripper: mean over points of last minus first keyframe, (3,)."""
    return (plan[:, -1] - plan[:, 0]).mean(0)


@dataclass
class EpisodeResult:
    seed: int
    success: bool = False
    steps: int = 0
    seconds: float = 0.0
    steps_to_success: int | None = None
    seconds_to_success: float | None = None
    planner_calls: int = 0
    replans: dict[str, int] = field(default_factory=dict)  # why a new plan was asked for
    faults: dict[str, int] = field(default_factory=lambda: dict.fromkeys(FAULTS, 0))
    fallbacks: dict[str, int] = field(default_factory=lambda: {"last_plan": 0, "no_plan": 0})
    planner_latency: list[float] = field(default_factory=list)
    policy_latency: list[float] = field(default_factory=list)
    plan_steps: list[int] = field(default_factory=list)  # the step at which each plan came into use
    errors: list[str] = field(default_factory=list)  # the first planner exceptions, "Type: message"
    tcp_path: list[list[float]] = field(default_factory=list)  # the TCP position after each step, metres
    # the task's progress flags (grasped, placed, ...), each true if it held at any step: env.milestones()
    milestones: dict[str, bool] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


class ClosedLoop:
    def __init__(self, executor: Executor, planner: Planner | None, config: LoopConfig, *,
                 clock=time.perf_counter, on_step=None) -> None:
        """``on_step(step, obs, plan)`` is called after every step (for videos); ``planner=None`` runs the
        executor alone (the base policy)."""
        self.executor, self.planner, self.config = executor, planner, config
        self.clock = clock
        self.on_step = on_step

    # ---- one episode ---------------------------------------------------------------------------------
    def run(self, env: LoopEnv, seed: int) -> EpisodeResult:
        try:
            return self._run(env, seed)
        except BaseException:  # Ctrl-C, SIGTERM: the process may end now
            self._let_the_planner_finish()
            raise

    def _let_the_planner_finish(self) -> None:
        """Wait (at most the planner timeout) for a planner call in flight: a process that ends while the
        planner's thread is inside the model aborts ("terminate called without an active exception")."""
        call = getattr(self, "_pending", None)
        if call is not None:
            call.done.wait(self.config.planner_timeout)

    def _run(self, env: LoopEnv, seed: int) -> EpisodeResult:
        cfg = self.config
        result = EpisodeResult(seed=seed)
        self._result, self._slot, self._env = result, PlanSlot(), env
        self._pending: _PlannerCall | None = None
        self._steps_since_plan = self._chunks_since_plan = self._gripper_held = 0
        self._plan_gripper = None
        self._plan_origin = self._request_origin = self._plan_displacement = None
        history: deque = deque(maxlen=max(self.executor.obs_horizon, getattr(self.planner, "history", 1)))
        obs = env.reset(seed)
        history.append(obs)
        self._first_obs = obs
        start = self.clock()
        if self.planner is not None:
            self._request(history, obs, reason="start", wait=True)
        chunk: list[np.ndarray] = []
        chunk_version = -1
        for step in range(cfg.max_steps):
            if self._pending is not None:
                self._collect(wait=False)
            plan, version = self._slot.read()
            if not chunk or version != chunk_version:
                if version != chunk_version and step > 0:
                    result.plan_steps.append(step)
                recent = list(history)
                _materialise(recent[-self.executor.obs_horizon:])  # rendering is not policy latency
                t0 = self.clock()
                chunk = list(self.executor.act(recent, plan))
                result.policy_latency.append(self.clock() - t0)
                chunk_version = version
            action = np.asarray(chunk.pop(0))
            obs, success = env.step(action)
            history.append(obs)
            result.steps = step + 1
            result.tcp_path.append([round(float(x), 5) for x in env.tcp_position(obs)])
            if self.on_step is not None:
                self.on_step(step, obs, plan)
            if success:
                result.success = True
                result.steps_to_success = step + 1
                result.seconds_to_success = self.clock() - start
                break
            if self.planner is not None and step + 1 < cfg.max_steps:  # no plan that could not be used
                reason = self._replan_reason(action, obs, chunk_done=not chunk)
                if reason:
                    self._request(history, obs, reason=reason, wait=cfg.mode == "sync")
        result.seconds = self.clock() - start
        if hasattr(env, "milestones"):
            result.milestones = env.milestones()
        return result

    # ---- when to plan --------------------------------------------------------------------------------
    def _replan_reason(self, action: np.ndarray, obs, *, chunk_done: bool) -> str | None:
        cfg = self.config
        self._steps_since_plan += 1
        self._chunks_since_plan += chunk_done
        gripper = np.sign(action[-1])
        if self._plan_gripper is None:
            self._plan_gripper = gripper
        if cfg.replan == "every":
            done = self._chunks_since_plan if cfg.replan_unit == "chunk" else self._steps_since_plan
            return "every" if done >= cfg.replan_every else None
        changed = gripper != 0 and gripper != self._plan_gripper
        self._gripper_held = self._gripper_held + 1 if changed else 0  # a flicker back resets the count
        if self._gripper_held >= cfg.gripper_debounce:
            return "gripper"
        moved = self._plan_displacement  # a plan that stays put has no goal to reach: the cap decides
        if moved is not None and self._plan_origin is not None:
            goal = self._plan_origin + moved
            if (np.linalg.norm(moved) > cfg.goal_tolerance
                    and np.linalg.norm(self._env.tcp_position(obs) - goal) < cfg.goal_tolerance):
                return "goal"
        return "cap" if self._steps_since_plan >= cfg.max_steps_per_plan else None

    # ---- calling the planner -------------------------------------------------------------------------
    def _request(self, history, obs, *, reason: str, wait: bool) -> None:
        self._steps_since_plan = self._chunks_since_plan = self._gripper_held = 0
        self._plan_gripper = None
        if self._pending is not None:  # one call at a time; a hung one is given up on when it times out
            self._collect(wait=False)
            if self._pending is not None:
                return
        self._result.replans[reason] = self._result.replans.get(reason, 0) + 1
        self._result.planner_calls += 1
        self._request_origin = np.asarray(self._env.tcp_position(obs), dtype=np.float64)
        frames = list(history)
        if getattr(self.planner, "first_frame", False):  # its oldest frame is the episode's first
            frames = [self._first_obs, *frames]
            _materialise(frames[:1])
        # lazily rendered frames are rendered here, on the loop's thread, which owns the renderer's GL context
        _materialise(frames[-getattr(self.planner, "history", len(frames)):])
        self._pending = _PlannerCall(self.planner, frames, self.clock)
        if wait:
            self._collect(wait=True)

    def _collect(self, *, wait: bool) -> None:
        call = self._pending
        remaining = self.config.planner_timeout - (self.clock() - call.started)
        if not call.done.wait(max(remaining, 0.0) if wait else 0.0):
            if remaining <= 0 or wait:
                self._pending = None
                self._fault("timeout")
            return
        self._pending = None
        plans, error = call.result
        self._result.planner_latency.append(call.seconds)
        if error is not None:
            if len(self._result.errors) < 3:
                self._result.errors.append(f"{type(error).__name__}: {error}"[:300])
            return self._fault("error")
        if plans.ndim == 3:
            plans = plans[None]
        if plans.ndim != 4 or plans.shape[-1] != 3 or not np.isfinite(plans).all():
            return self._fault("invalid")
        if self.config.max_plan_spread > 0 and plan_spread(plans) > self.config.max_plan_spread:
            return self._fault("uncertain")
        self._plan_origin = self._request_origin
        self._plan_displacement = predicted_displacement(plans[0])  # once per plan, not once per step
        self._slot.publish(plans[0])

    def _fault(self, kind: str) -> None:
        self._result.faults[kind] += 1
        current, _ = self._slot.read()
        if self.config.fallback == "last_plan" and current is not None:
            self._result.fallbacks["last_plan"] += 1
        else:
            self._result.fallbacks["no_plan"] += 1
            if current is not None:
                self._slot.publish(None)
                self._plan_displacement = None
