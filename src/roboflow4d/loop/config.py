"""How the closed loop decides when to plan, and what it does when the planner fails."""

from __future__ import annotations

from dataclasses import dataclass

from roboflow4d.config import config_from_dict
from roboflow4d.errors import RoboFlow4DError


@dataclass(frozen=True)
class LoopConfig:
    """Replanning rule, planner mode and fault handling of :class:`~roboflow4d.loop.runner.ClosedLoop`.

    ``replan="atomic"`` (the paper's): a new plan when the current atomic task is complete, which is the
    first of: the gripper command changes sign and holds the new sign for ``gripper_debounce`` steps (grasp
    or release: the boundary the flow data is cut at, with make-flows' ``--debounce``);
    the gripper is within ``goal_tolerance`` of where the plan says it ends up; ``max_steps_per_plan``
    executor steps have passed. ``replan="every"``: a new plan every ``replan_every`` executor steps, or with
    ``replan_unit="chunk"`` every ``replan_every`` whole action chunks (the paper's fast/slow ratio r). A
    new plan makes the policy drop the rest of its chunk, so counting steps with r shorter than the chunk
    cuts every chunk short; counting chunks never does.
    """

    replan: str = "atomic"  # "atomic" or "every"
    replan_every: int = 8  # r, for replan="every"
    replan_unit: str = "step"  # what r counts: executor steps ("step") or whole action chunks ("chunk")
    max_steps_per_plan: int = 40
    gripper_debounce: int = 1  # executed steps a new gripper sign must hold before it ends the atomic task
    goal_tolerance: float = 0.02  # metres
    mode: str = "sync"  # "sync": the policy waits for each plan; "async": it acts on the last plan meanwhile
    planner_timeout: float = 10.0  # seconds; a plan that takes longer counts as a fault
    fallback: str = "last_plan"  # on a fault: keep the last valid plan ("last_plan") or act without ("no_plan")
    plan_samples: int = 1  # plans per call; with more, their spread can be checked
    max_plan_spread: float = 0.0  # metres; > 0: a plan whose samples spread more at the goal is a fault
    max_steps: int = 100  # the episode's step budget

    def __post_init__(self) -> None:
        if self.replan not in ("atomic", "every"):
            raise RoboFlow4DError(f"replan must be 'atomic' or 'every', got {self.replan!r}")
        if self.replan_unit not in ("step", "chunk"):
            raise RoboFlow4DError(f"replan_unit must be 'step' or 'chunk', got {self.replan_unit!r}")
        if self.mode not in ("sync", "async"):
            raise RoboFlow4DError(f"mode must be 'sync' or 'async', got {self.mode!r}")
        if self.fallback not in ("last_plan", "no_plan"):
            raise RoboFlow4DError(f"fallback must be 'last_plan' or 'no_plan', got {self.fallback!r}")
        for name in ("replan_every", "max_steps_per_plan", "plan_samples", "max_steps", "gripper_debounce"):
            if getattr(self, name) < 1:
                raise RoboFlow4DError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.planner_timeout <= 0:
            raise RoboFlow4DError(f"planner_timeout must be > 0 seconds, got {self.planner_timeout}")

    @classmethod
    def from_dict(cls, data: dict) -> LoopConfig:
        return config_from_dict(cls, data)
