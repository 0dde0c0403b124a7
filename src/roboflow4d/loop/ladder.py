"""The plan-error ladder: how accurate must a planner be for its plans to pay?

:class:`OffsetPlanner` wraps a planner (the oracle, in ``roboflow4d reproduce``) and moves each of its plans'
goal by a random 3D offset: a length drawn from ``lengths`` (one value: a fixed rung of the ladder; several:
an error distribution, e.g. a world model's own in-loop errors) and a direction uniform on the sphere. The
first keyframe (where the gripper is now) stays; keyframe k of K moves by k / (K - 1) of the offset, so the
plan bends smoothly towards the wrong goal. Offsets come from a generator of their own, reseeded with each
episode, so the wrapped planner draws exactly what it draws unwrapped, and length 0 gives its plans unchanged.

:class:`GivenGoalPlanner` is the other end: the world model's own plans, but with the oracle's goal given to
its FlowDiT in place of the goal it reads (a model with a goal module, ``eval --given-goal``). How far it
gets says how much a perfect goal reading would be worth to this world model, and so whether the reading or
the rest of the plan holds it back.

With ``snap`` (``eval --given-goal --snap-goal``) its plans are bent so that their points' centroid at the
last keyframe is exactly the oracle's goal (:func:`~roboflow4d.model.goal.module.snap_to_goal`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.loop.plan_error import WithReference, reference_holds


def in_loop_goal_errors(results: str | Path) -> tuple[tuple[int, tuple[float, ...]], ...]:
    """The goal errors (metres) of the plans in an ``eval --plan-error`` results file, per atomic task:
    ((task, errors), ...), a world model's own in-loop error distribution for the ladder's rung of it
    (``eval --plan-offset-from``). Where the plans record whether their reference holds, only those that do
    (:func:`~roboflow4d.loop.plan_error.reference_holds`): elsewhere the oracle's plan is no reference and the
    "error" no error."""
    path = Path(results)
    try:
        episodes = json.loads(path.read_text())["episodes"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RoboFlow4DError(f"{path} is not an eval results file ({err}); give the --out of an eval run "
                              "with --plan-error") from err
    plans = [p for e in episodes for p in e.get("plan_errors", [])]
    if not plans:
        raise RoboFlow4DError(f"{path} holds no plan errors: run its eval with --plan-error")
    if any("grasp_agrees" in p for p in plans):
        plans = reference_holds(plans)
        if not plans:
            raise RoboFlow4DError(f"{path}: no plan's oracle reference holds (the robot never held what the expert "
                                  "held): there are no errors to draw from")
    tasks = sorted({int(p["atomic_task"]) for p in plans})
    return tuple((t, tuple(float(p["goal_error"]) for p in plans if int(p["atomic_task"]) == t)) for t in tasks)


def random_offset(length: float, rng: np.random.Generator) -> np.ndarray:
    """A 3D vector of ``length`` whose direction is uniform on the sphere."""
    direction = rng.standard_normal(3)
    return length * direction / np.linalg.norm(direction)


def offset_plans(plans: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``plans`` (..., N, K, 3) with keyframe k moved by k / (K - 1) of ``offset`` (3,)."""
    k = plans.shape[-2]
    weights = np.arange(k, dtype=np.float64) / max(k - 1, 1)
    return (plans + weights[:, None] * np.asarray(offset, np.float64)).astype(plans.dtype)


class OffsetPlanner:
    """``planner``'s plans with their goal moved by a random offset (see the module docstring). ``lengths``:
    one length, several (one drawn per plan), or several per atomic task (``((task, lengths), ...)`` as
    :func:`in_loop_goal_errors` gives them: each plan's length is drawn from the errors of the atomic task
    the wrapped oracle cut it from, its ``last_segment``; a task without errors of its own draws from all)."""

    def __init__(self, planner, lengths, seed: int = 0):
        per_task = dict(lengths) if _is_per_task(lengths) else {None: lengths}
        self.lengths = {task: _checked_lengths(values) for task, values in per_task.items()}
        self.pooled = np.concatenate(list(self.lengths.values()))
        self.planner = planner
        self.rng = np.random.default_rng([seed, 7])

    def __getattr__(self, name):  # history, first_frame, close: the wrapped planner's
        if name == "planner":
            raise AttributeError(name)
        return getattr(self.planner, name)

    def reseed(self, seed: int) -> None:
        self.planner.reseed(seed)
        self.rng = np.random.default_rng([seed, 7])  # not the planner's own stream

    def plan(self, history: list) -> np.ndarray:
        plans = np.asarray(self.planner.plan(history))
        if None in self.lengths:  # the same lengths for every plan
            lengths = self.lengths[None]
        else:  # the lengths of the atomic task the oracle cut this plan from
            lengths = self.lengths.get(getattr(self.planner, "last_segment", None), self.pooled)
        length = lengths[self.rng.integers(len(lengths))] if len(lengths) > 1 else lengths[0]
        return offset_plans(plans, random_offset(float(length), self.rng))


def _is_per_task(lengths) -> bool:
    return isinstance(lengths, (tuple, list)) and len(lengths) > 0 and all(
        isinstance(x, (tuple, list)) and len(x) == 2 and not np.isscalar(x[1]) for x in lengths)


def _checked_lengths(values) -> np.ndarray:
    lengths = np.atleast_1d(np.asarray(values, dtype=np.float64))
    if lengths.size == 0 or not np.isfinite(lengths).all() or (lengths < 0).any():
        raise RoboFlow4DError(f"plan offsets must be lengths >= 0 in metres, got {lengths.tolist()}")
    return lengths


class GivenGoalPlanner(WithReference):
    """``planner``'s plans (a :class:`~roboflow4d.loop.adapters.WorldModelPlanner` of a goal model in this
    process) with the goal of ``reference``'s plan from the same state and points (an oracle) given in
    place of the model's reading: the centroid of the reference's points at its goal keyframe. Without query
    points or a reference from this frame the model plans on its own reading. ``snap``: each plan is then
    snapped onto the goal it was given (onto its own reading where it had none)."""

    def __init__(self, planner, reference, snap: bool = False):
        super().__init__(planner, reference)
        self.snap = snap

    def plan(self, history: list) -> np.ndarray:
        request = self.planner.request(history)
        reference = self.reference_plan(history, request.query_points)
        goal = None if reference is None else reference[:, -1].mean(0)
        return self.planner.backend.plan(request, goal=goal, snap=self.snap)
