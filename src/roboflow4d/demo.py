"""The main job on the embedded default: closed-loop episodes with a task's shipped checkpoints (PushCube;
``--task PickCube-v1`` the other shipped pair).

The shipped RoboFlow4D plans, the shipped flow-conditioned policy acts, on the CPU; it prints the success
rate and the planner and policy latencies, writes the results (JSON and markdown), a GIF of each of the
first episodes with the current plan drawn in, and an image strip of the first episode. Each pair runs
with the loop settings its results were measured with (those of ``roboflow4d reproduce``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.loop.config import LoopConfig
from roboflow4d.reproduce.stages import STEP_BUDGETS, ReproduceConfig

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


@dataclass(frozen=True)
class ShippedPair:
    """A task's shipped world model and policy (folders under checkpoints/) and how the loop runs them."""

    world_model: str
    policy: str
    loop: LoopConfig = field(default_factory=LoopConfig)
    snap_goal: bool = False  # plans snapped onto the world model's goal reading (eval --snap-goal)


def _model_arm_loop(env_id: str) -> LoopConfig:
    """The loop of the reproduction's model arm: a plan every ``plan_every`` action chunks, the task's step budget."""
    return LoopConfig(replan="every", replan_every=ReproduceConfig.plan_every, replan_unit="chunk",
                      max_steps=STEP_BUDGETS[env_id])


# each run as the reproduction's model arm runs it; PickCube's plans end at the goal its world model reads
SHIPPED = {
    "PushCube-v1": ShippedPair("pushcube-push", "pushcube-dit-cpu-tiny", _model_arm_loop("PushCube-v1")),
    "PickCube-v1": ShippedPair("pickcube-pick-goal", "pickcube-dit-cpu-tiny", _model_arm_loop("PickCube-v1"),
                               snap_goal=True),
}


def shipped_pair(env_id: str) -> tuple[Path, Path]:
    """The shipped world model and policy of a task; a task without a pair is refused with those that have one."""
    from roboflow4d.envs.maniskill import check_env_id

    check_env_id(env_id)
    if env_id not in SHIPPED:
        raise RoboFlow4DError(f"no checkpoints of {env_id} are shipped; --task one of {', '.join(sorted(SHIPPED))}, "
                              "or train a pair (make reproduce-maniskill) and run it with roboflow4d eval")
    pair = SHIPPED[env_id]
    return CHECKPOINTS / pair.world_model, CHECKPOINTS / pair.policy


def run_demo(out: Path, episodes: int = 5, seed: int = 1000, env_id: str = "PushCube-v1",
             world_model: Path | None = None, policy: Path | None = None, compile: bool = False) -> dict:
    from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
    from roboflow4d.viz.rollout import gif_strip

    loop, snap_goal = LoopConfig(), False
    if world_model is None or policy is None:
        world_model, policy = shipped_pair(env_id)
        loop, snap_goal = SHIPPED[env_id].loop, SHIPPED[env_id].snap_goal
    for folder in (world_model, policy):
        if not folder.is_dir():
            raise RoboFlow4DError(f"{folder} is missing: the demo runs the checkpoints shipped in checkpoints/")
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.json"
    results.unlink(missing_ok=True)  # the demo always runs afresh
    print(f"{episodes} closed-loop {env_id} episodes (seeds {seed}..{seed + episodes - 1}): "
          f"planner {world_model.name}, policy {policy.name}")
    summary = evaluate_closed_loop(env_id, policy, world_model, episodes=episodes, seed=seed, loop=loop,
                                   out=results, video_dir=out / "videos", video_episodes=2, compile=compile,
                                   snap_goal=snap_goal)
    strip = gif_strip(out / "videos" / f"{env_id}_seed{seed}.gif", out / "rollout.png")
    print(results.with_suffix(".md").read_text())
    print(f"results: {results}\nvideos:  {out / 'videos'}\nstrip:   {strip}")
    return summary
