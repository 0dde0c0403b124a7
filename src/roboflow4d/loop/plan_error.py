"""Plan error in the loop: each plan a planner makes in a closed-loop episode, compared with the oracle's plan
from the same observation and the same query points (:class:`~roboflow4d.loop.oracle.OraclePlanner`).

Offline accuracy (``eval-flow``) measures a world model on the demonstrations' states; in the loop it plans
from wherever the policy got to. :class:`ReferencedPlanner` wraps the world model's planner and, after each
plan, asks the oracle for its plan from the same frame and points, and keeps per plan: ``horizon_l2`` (the
mean distance of the points at the last keyframe, as ``eval-flow`` reports it), ``goal_error`` (the distance
between the two plans' centroids at the last keyframe: where the gripper is sent), ``goal_offset`` (that
difference as a vector, world frame) and ``goal_along`` (its signed part along the reference's travel, from
its first keyframe's centroid to its last: negative where the plan falls short), ``atomic_task`` (the
index of the expert's atomic task the reference was cut from: 0 the first, e.g. PickCube's reach) and, on
ManiSkill, ``grasp_agrees``: whether the robot held what the expert held at the matched frame (the task's
grasp flags, e.g. PickCube's ``is_grasped``, agree).

The oracle matches the robot's state only, so where the scene has left the expert's its plan is no
reference: after a grasp that failed, the closed gripper matches the expert's carry while the cube is still
on the table, and a world model that plans a new reach is "wrong" by the whole carry. The summary therefore
gives every error twice: over all plans, and over the plans whose reference holds (``grasp_agrees``). Beside
the error lengths it gives their mean vector, ``goal_bias``: random errors average out over many plans,
systematic ones do not. The reference is computed in the planner's call, so planner latency includes it
(milliseconds).
"""

from __future__ import annotations

import numpy as np

from roboflow4d.errors import RoboFlow4DError


def plan_errors(plan: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Errors of one plan (N, K, 3) against its reference (N, K, 3), metres."""
    horizon = float(np.linalg.norm(plan[:, -1] - reference[:, -1], axis=-1).mean())
    offset = (plan[:, -1].mean(0) - reference[:, -1].mean(0)).astype(np.float64)
    travel = (reference[:, -1].mean(0) - reference[:, 0].mean(0)).astype(np.float64)
    along = float(offset @ travel / np.linalg.norm(travel)) if np.linalg.norm(travel) > 1e-6 else 0.0
    return {"horizon_l2": round(horizon, 5), "goal_error": round(float(np.linalg.norm(offset)), 5),
            "goal_offset": [round(float(v), 5) for v in offset], "goal_along": round(along, 5)}


class WithReference:
    """A planner wrapped together with ``reference``, an oracle that plans from the same state: the base of
    the wrappers that compare with its plans (:class:`ReferencedPlanner`) or borrow from them
    (:class:`~roboflow4d.loop.ladder.GivenGoalPlanner`). Reseeding and closing reach both."""

    def __init__(self, planner, reference):
        self.planner, self.reference = planner, reference

    def __getattr__(self, name):  # history, first_frame, last_query_points, spec: the wrapped planner's
        if name in ("planner", "reference"):
            raise AttributeError(name)
        return getattr(self.planner, name)

    def reseed(self, seed: int) -> None:
        self.planner.reseed(seed)
        self.reference.reseed(seed)

    def reference_plan(self, history: list, uv: np.ndarray | None) -> np.ndarray | None:
        """The reference's plan (N, K, 3) for the query points ``uv`` on the newest frame; None without points,
        without an expert for this episode, or where the oracle has no plan from this frame."""
        if uv is None or self.reference.expert is None:
            return None
        try:
            return self.reference.plan(history, uv=uv)[0]
        except RoboFlow4DError:
            return None

    def close(self) -> None:
        for planner in (self.planner, self.reference):
            if hasattr(planner, "close"):
                planner.close()


class ReferencedPlanner(WithReference):
    """``planner``'s plans, unchanged, each compared with ``reference``'s (an oracle) from the same state."""

    def __init__(self, planner, reference):
        super().__init__(planner, reference)
        self.errors: list[dict] = []

    def reseed(self, seed: int) -> None:
        super().reseed(seed)
        self.errors = []

    def take_errors(self) -> list[dict]:
        """The episode's plan errors so far (one dict per plan that had query points and a reference)."""
        errors, self.errors = self.errors, []
        return errors

    def plan(self, history: list) -> np.ndarray:
        plans = np.asarray(self.planner.plan(history))
        reference = self.reference_plan(history, getattr(self.planner, "last_query_points", None))
        if reference is None:  # no reference from this frame: the plan stands, unmeasured
            return plans
        sample = plans.reshape(-1, *plans.shape[-3:])[0]
        error = {**plan_errors(sample, reference), "atomic_task": self.reference.last_segment}
        agrees = getattr(self.reference, "last_grasp_agrees", None)
        if agrees is not None:
            error["grasp_agrees"] = agrees
        self.errors.append(error)
        return plans


def summarise_plan_errors(episodes: list[dict]) -> dict:
    """Median and mean of each error over all plans, and per atomic task: {"all": {...}, "0": {...}, ...};
    where plans carry ``grasp_agrees``, the same over the plans whose reference holds, under "matched"."""
    plans = [p for e in episodes for p in e.get("plan_errors", [])]
    summary = _summarise(plans)
    if summary and any("grasp_agrees" in p for p in plans):
        summary["matched"] = _summarise(reference_holds(plans))
    return summary


def reference_holds(plans: list[dict]) -> list[dict]:
    """The plans whose oracle reference holds: those that record ``grasp_agrees`` and agree."""
    return [p for p in plans if p.get("grasp_agrees") is True]


def _summarise(plans: list[dict]) -> dict:
    """{"all": stats, "<atomic task>": stats, ...} of ``plans``; {} for none."""
    def stats(group: list[dict]) -> dict:
        out = {"plans": len(group)}
        for key in ("horizon_l2", "goal_error", "goal_along"):
            values = [p[key] for p in group if key in p]  # records made before goal_along lack it
            if values:
                out[key] = {"median": float(np.median(values)), "mean": float(np.mean(values))}
        offsets = [p["goal_offset"] for p in group if "goal_offset" in p]
        if offsets:
            bias = np.mean(offsets, axis=0)
            out["goal_bias"] = {"vector": [round(float(v), 5) for v in bias],
                                "length": round(float(np.linalg.norm(bias)), 5)}
        return out

    tasks = sorted({p["atomic_task"] for p in plans})
    return {"all": stats(plans), **{str(t): stats([p for p in plans if p["atomic_task"] == t]) for t in tasks}} \
        if plans else {}
