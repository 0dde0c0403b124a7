"""The named world-model recipes of docs/recipes.md: a model preset and the data commands it needs, written
once here. ``scripts/recipe.sh NAME`` runs one from demos to its records, and ``roboflow4d reproduce``
trains each task's recipe as its world model (:mod:`roboflow4d.reproduce.stages`).

``python -m roboflow4d.recipes NAME`` prints a recipe as shell assignments (what ``scripts/recipe.sh`` reads).
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass

from roboflow4d.errors import RoboFlow4DError

TEST_SEED = 30000  # the sealed test demos of every task start here: no demo, choice or evaluation uses them
TEST_DEMOS = 30


@dataclass(frozen=True)
class GoalViews:
    """One ``goal-views`` file the recipe trains on: ``views`` renders per training episode of ``frame``."""

    frame: str  # "first": the episode's first frame (--goal-views); "carry": carry frames (--start-views)
    views: int


@dataclass(frozen=True)
class Recipe:
    name: str
    env: str
    demos: int  # motion-planned demos from seed 0
    preset: str  # train-flow --preset
    steps: int
    flow_args: tuple[str, ...] = ()  # make-flows options beyond --demos and --out
    goal_views: tuple[GoalViews, ...] = ()
    batch_size: int = 16

    @property
    def first_frame(self) -> bool:
        """Whether the model's oldest history frame is the episode's first (make-flows --first-frame)."""
        return "--first-frame" in self.flow_args


RECIPES = {r.name: r for r in (
    Recipe("push", "PushCube-v1", demos=400, preset="cpu-tiny", steps=3000),
    Recipe("stack-goal", "StackCube-v1", demos=100, preset="stack-goal", steps=3000),
    Recipe("pick-goal", "PickCube-v1", demos=300, preset="pick-goal", steps=3200,
           flow_args=("--query-frame", "first", "--first-frame"),
           goal_views=(GoalViews("first", 24), GoalViews("carry", 16))),
)}


def recipe_of_task(env_id: str) -> Recipe | None:
    """The recipe recommended for a task, if it has one."""
    return next((r for r in RECIPES.values() if r.env == env_id), None)


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise RoboFlow4DError(f"unknown recipe {name!r}: choose {', '.join(RECIPES)}")
    return RECIPES[name]


def shell_assignments(recipe: Recipe) -> str:
    """The recipe as bash assignments: env, demos, steps, preset, batch, flows_args=(...), goal_views=(N:frame)."""
    values = {"env": recipe.env, "demos": str(recipe.demos), "steps": str(recipe.steps), "preset": recipe.preset,
              "batch": str(recipe.batch_size)}
    lines = [f"{key}={shlex.quote(value)}" for key, value in values.items()]
    lines.append(f"flows_args=({' '.join(map(shlex.quote, recipe.flow_args))})")
    lines.append(f"goal_views=({' '.join(f'{v.views}:{v.frame}' for v in recipe.goal_views)})")
    return "\n".join(lines)


if __name__ == "__main__":
    try:
        print(shell_assignments(get_recipe(sys.argv[1] if len(sys.argv) > 1 else "")))
    except RoboFlow4DError as err:
        sys.exit(f"error: {err}")
