"""``roboflow4d eval``: closed-loop episodes of a policy (with or without a RoboFlow4D planner) on ManiSkill3
or LIBERO.

Episode i runs on seed ``seed + i`` (on LIBERO: the benchmark's initial state ``seed + i`` of the task); the
planner's and the policy's random generators are reseeded from the episode seed, so each episode is
reproducible on its own (in ``sync`` mode; ``async`` depends on timing). The results file (JSON, written
atomically after every episode) is also the resume point: re-run the same command and finished episodes are
kept; a file written with other settings is refused. A markdown summary is written beside it.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
from pathlib import Path

import numpy as np
from tqdm import tqdm

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate.stats import wilson_interval
from roboflow4d.fileio import atomic_path, write_json
from roboflow4d.loop.config import LoopConfig
from roboflow4d.loop.runner import ClosedLoop


def _model_folder(path: Path, config_name: str) -> Path:
    """A training run folder (train-policy, train-flow) or the model folder inside it."""
    return path / "model" if (path / "model" / config_name).is_file() else path


def _quantiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None, "count": 0}
    return {"median": statistics.median(values), "p95": float(np.percentile(values, 95)), "count": len(values)}


def summarise(episodes: list[dict]) -> dict:
    n = len(episodes)
    wins = [e for e in episodes if e["success"]]
    low, high = wilson_interval(len(wins), n)
    faults = {k: sum(e["faults"][k] for e in episodes) for k in episodes[0]["faults"]} if episodes else {}
    fallbacks = {k: sum(e["fallbacks"][k] for e in episodes) for k in episodes[0]["fallbacks"]} if episodes else {}
    return {
        "episodes": n, "successes": len(wins), "success_rate": len(wins) / n if n else 0.0,
        "wilson_95": [low, high],
        "steps_to_success_mean": statistics.mean(e["steps_to_success"] for e in wins) if wins else None,
        "seconds_to_success_mean": statistics.mean(e["seconds_to_success"] for e in wins) if wins else None,
        "planner_latency_s": _quantiles([x for e in episodes for x in e["planner_latency"]]),
        "policy_latency_s": _quantiles([x for e in episodes for x in e["policy_latency"]]),
        "planner_calls_per_episode": statistics.mean(e["planner_calls"] for e in episodes) if n else 0.0,
        # wall time per executed step: simulation, rendering, policy chunks and plans together
        "control_step_s": sum(e["seconds"] for e in episodes) / max(sum(e["steps"] for e in episodes), 1),
        "faults": faults, "fallbacks": fallbacks,
    }


def markdown_summary(meta: dict, summary: dict) -> str:
    def ms(q):
        return "-" if q["median"] is None else f"{q['median'] * 1e3:.1f} / {q['p95'] * 1e3:.1f}"

    lo, hi = summary["wilson_95"]
    steps = summary["steps_to_success_mean"]
    rows = [
        ("task", meta["env"]), ("policy", meta["policy"]), ("planner", meta["planner"] or "none (base policy)"),
        ("episodes (seeds)", f"{summary['episodes']} ({meta['seed']}..{meta['seed'] + summary['episodes'] - 1})"),
        ("success", f"{summary['successes']}/{summary['episodes']} = {summary['success_rate']:.0%} "
                    f"(95% Wilson {lo:.0%}-{hi:.0%})"),
        ("steps to success (mean)", "-" if steps is None else f"{steps:.1f}"),
        ("planner latency ms (median / p95)", ms(summary["planner_latency_s"])),
        ("policy latency ms per chunk (median / p95)", ms(summary["policy_latency_s"])),
        ("planner calls per episode", f"{summary['planner_calls_per_episode']:.2f}"),
        ("faults / fallbacks", f"{summary['faults']} / {summary['fallbacks']}"),
        ("step budget", str(meta["loop"]["max_steps"])),
    ]
    return "| | |\n| --- | --- |\n" + "".join(f"| {k} | {v} |\n" for k, v in rows)


ORACLE = "oracle"  # --planner oracle: the expert's own future flow (roboflow4d.loop.oracle)


def default_seed(env_id: str) -> int:
    """Where evaluation seeds start: the benchmark's first initial state on LIBERO, 1000 on ManiSkill (clear of
    the demonstration seeds, which start at 0)."""
    from roboflow4d.envs.libero import is_libero

    return 0 if is_libero(env_id) else 1000


def default_max_steps(env_id: str) -> int:
    from roboflow4d.envs.libero import STEP_BUDGETS, is_libero, parse_env_id

    return STEP_BUDGETS[parse_env_id(env_id)[0]] if is_libero(env_id) else 100


def make_loop_env(env_id: str, *, episodes: int, seed: int, planner, max_steps: int):
    """The loop environment of a ManiSkill or LIBERO env id, after checking what it can run."""
    from roboflow4d.envs.libero import NUM_INIT_STATES, is_libero, parse_env_id

    if not is_libero(env_id):
        from roboflow4d.loop.maniskill import ManiSkillLoopEnv

        return ManiSkillLoopEnv(env_id, max_steps=max_steps)
    parse_env_id(env_id)
    if seed < 0 or seed + episodes > NUM_INIT_STATES:
        raise RoboFlow4DError(f"{env_id}: episodes run on the benchmark's initial states 0..{NUM_INIT_STATES - 1}; "
                              f"--seed {seed} --episodes {episodes} goes past them")
    if planner is not None and str(planner) == ORACLE:
        raise RoboFlow4DError("--planner oracle needs ManiSkill's motion planner; on LIBERO use a RoboFlow4D model")
    from roboflow4d.loop.libero import LiberoLoopEnv

    return LiberoLoopEnv(env_id)


def evaluate_closed_loop(env_id: str, policy: str | Path, planner: str | Path | None, *, episodes: int,
                         seed: int, loop: LoopConfig, out: str | Path, video_dir: str | Path | None = None,
                         video_episodes: int = 2, progress: bool = True, compile: bool = False) -> dict:
    """Closed-loop episodes ``seed``, ``seed + 1``, ... (see the module docstring). ``compile``: the fast
    inference path of :mod:`roboflow4d.model.fast` for the policy and the planner (same results to float
    rounding, a minute or two of compilation before the first episode)."""
    import torch

    from roboflow4d.loop.maniskill import PolicyExecutor, WorldModelPlanner
    from roboflow4d.model.fast import optimise_for_acting, optimise_for_planning
    from roboflow4d.model.roboflow4d import RoboFlow4D
    from roboflow4d.policy.policy import FlowPolicy

    out = Path(out)
    meta = {"env": env_id, "policy": str(policy), "planner": str(planner) if planner else None, "seed": seed,
            "loop": dataclasses.asdict(loop), "compiled": compile}
    done: list[dict] = []
    if out.exists():
        previous = json.loads(out.read_text())
        if previous.get("meta") != meta:
            raise RoboFlow4DError(f"{out} holds results of other settings ({previous.get('meta')}); "
                                  "use another --out")
        done = previous["episodes"]
    torch.set_num_threads(1)  # single-sample inference and a CPU simulator: threads only contend
    fl_policy = FlowPolicy.from_pretrained(_model_folder(Path(policy), "policy_config.json"))
    if compile:
        fl_policy = optimise_for_acting(fl_policy)
    if fl_policy.flow is not None and planner is None:
        print("note: a flow policy without --planner acts on its no-plan token throughout")
    model = None  # loaded before the simulator starts: a bad folder is refused at once
    if planner is not None and str(planner) != ORACLE:
        model = RoboFlow4D.from_pretrained(_model_folder(Path(planner), "config.json"))
    env = make_loop_env(env_id, episodes=episodes, seed=seed, planner=planner, max_steps=loop.max_steps)
    executor = PolicyExecutor(fl_policy)
    world = None
    first = env.reset(seed)  # the gripper's segmentation ids are known after the first reset
    if planner is not None and str(planner) == ORACLE:
        from roboflow4d.loop.oracle import OraclePlanner

        world = OraclePlanner(env_id, env.link_seg_ids, num_points=fl_policy.config.num_points,
                              num_keyframes=fl_policy.config.num_keyframes)  # each episode reseeds it
    elif model is not None:
        world = WorldModelPlanner(optimise_for_planning(model) if compile else model, env.instruction,
                                  env.link_seg_ids, num_samples=loop.plan_samples)
    if compile:  # compile now: a first plan that takes a minute would count as a planner timeout
        plan = world.plan([first])[0] if isinstance(world, WorldModelPlanner) else None  # the oracle compiles nothing
        executor.act([first], plan)
    try:
        for i in tqdm(range(len(done), episodes), desc="eval", disable=not progress, initial=len(done),
                      total=episodes):
            episode_seed = seed + i
            executor.reseed(episode_seed)
            if world is not None:
                world.reseed(episode_seed)
            frames = [] if video_dir and i < video_episodes else None
            on_step = None
            if frames is not None:
                from roboflow4d.viz.rollout import draw_plan

                def on_step(step, obs, plan, frames=frames, episode_seed=episode_seed):
                    frames.append(draw_plan(obs["rgb"], plan, obs["intrinsic"], obs["extrinsic"],
                                            caption=f"{env_id} seed {episode_seed} step {step + 1}"))
            result = ClosedLoop(executor, world, loop, on_step=on_step).run(env, episode_seed)
            done.append(result.to_dict())
            if frames:
                from roboflow4d.viz.rollout import save_gif

                save_gif(frames, Path(video_dir) / f"{env_id}_seed{episode_seed}.gif")
            write_json(out, {"meta": meta, "episodes": done, "summary": summarise(done)})
    finally:
        env.close()
        if hasattr(world, "close"):
            world.close()
    summary = summarise(done)
    write_json(out, {"meta": meta, "episodes": done, "summary": summary})
    with atomic_path(out.with_suffix(".md")) as tmp:
        tmp.write_text(markdown_summary(meta, summary))
    return summary
