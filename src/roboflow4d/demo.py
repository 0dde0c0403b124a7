"""The main job on the embedded default: closed-loop episodes with a task's shipped checkpoints (PushCube).

The shipped RoboFlow4D plans, the shipped flow-conditioned policy acts, on the CPU; it prints the success
rate and the planner and policy latencies, writes the results (JSON and markdown), a GIF of each of the
first episodes with the current plan drawn in, and an image strip of the first episode.
"""

from __future__ import annotations

from pathlib import Path

from roboflow4d.errors import RoboFlow4DError

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
# each task's shipped pair: (world model, policy) folders under checkpoints/
SHIPPED = {"PushCube-v1": ("pushcube-cpu-tiny", "pushcube-dp-cpu-tiny")}
WORLD_MODEL, POLICY = (CHECKPOINTS / name for name in SHIPPED["PushCube-v1"])


def shipped_pair(env_id: str) -> tuple[Path, Path]:
    """The shipped world model and policy of a task; a task without a pair is refused with those that have one."""
    from roboflow4d.envs.maniskill import check_env_id

    check_env_id(env_id)
    if env_id not in SHIPPED:
        raise RoboFlow4DError(f"no checkpoints of {env_id} are shipped; --task one of {', '.join(sorted(SHIPPED))}, "
                              "or train a pair (make reproduce-maniskill) and run it with roboflow4d eval")
    world_model, policy = SHIPPED[env_id]
    return CHECKPOINTS / world_model, CHECKPOINTS / policy


def run_demo(out: Path, episodes: int = 5, seed: int = 1000, env_id: str = "PushCube-v1",
             world_model: Path | None = None, policy: Path | None = None, compile: bool = False) -> dict:
    from roboflow4d.evaluate.closed_loop import evaluate_closed_loop
    from roboflow4d.loop.config import LoopConfig
    from roboflow4d.viz.rollout import gif_strip

    if world_model is None or policy is None:
        world_model, policy = shipped_pair(env_id)
    for folder in (world_model, policy):
        if not folder.is_dir():
            raise RoboFlow4DError(f"{folder} is missing: the demo runs the checkpoints shipped in checkpoints/")
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.json"
    results.unlink(missing_ok=True)  # the demo always runs afresh
    print(f"{episodes} closed-loop {env_id} episodes (seeds {seed}..{seed + episodes - 1}): "
          f"planner {world_model.name}, policy {policy.name}")
    summary = evaluate_closed_loop(env_id, policy, world_model, episodes=episodes, seed=seed, loop=LoopConfig(),
                                   out=results, video_dir=out / "videos", video_episodes=2, compile=compile)
    strip = gif_strip(out / "videos" / f"{env_id}_seed{seed}.gif", out / "rollout.png")
    print(results.with_suffix(".md").read_text())
    print(f"results: {results}\nvideos:  {out / 'videos'}\nstrip:   {strip}")
    return summary
