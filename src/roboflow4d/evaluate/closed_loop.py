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
from roboflow4d.evaluate.compatibility import ORACLE, check_loop_models, model_folder
from roboflow4d.evaluate.stats import wilson_interval
from roboflow4d.fileio import atomic_path, output_file, write_json
from roboflow4d.loop.config import LoopConfig
from roboflow4d.loop.plan_error import summarise_plan_errors
from roboflow4d.loop.runner import ClosedLoop
from roboflow4d.serve import is_planner_url


def _quantiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None, "count": 0}
    return {"median": statistics.median(values), "p95": float(np.percentile(values, 95)), "count": len(values)}


def plan_ages(episode: dict) -> list[int]:
    """How old the plan was at each executed step of an episode: steps since it came into use (its
    ``plan_steps``; the first plan at step 0). A base policy's steps count as acting on a plan of age 0."""
    starts = [0, *episode.get("plan_steps", [])]
    ends = [*starts[1:], episode["steps"]]
    return [age for s, e in zip(starts, ends, strict=True) for age in range(e - s)]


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
        "plan_age_steps": _quantiles([float(a) for e in episodes for a in plan_ages(e)]),
        # wall time per executed step: simulation, rendering, policy chunks and plans together
        "control_step_s": sum(e["seconds"] for e in episodes) / max(sum(e["steps"] for e in episodes), 1),
        "faults": faults, "fallbacks": fallbacks,
        "milestones": _milestone_counts(episodes),
        **({"plan_error": summarise_plan_errors(episodes)} if any("plan_errors" in e for e in episodes) else {}),
    }


def _milestone_counts(episodes: list[dict]) -> dict[str, int]:
    """Episodes that reached each of the task's progress flags (those every episode reports)."""
    keys = set.intersection(*(set(e.get("milestones", {})) for e in episodes)) if episodes else set()
    return {k: sum(bool(e["milestones"][k]) for e in episodes) for k in sorted(keys)}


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
        ("progress flags reached (episodes)", ", ".join(f"{k} {v}" for k, v in summary["milestones"].items())
         or "-"),
        ("step budget", str(meta["loop"]["max_steps"])),
    ]
    return "| | |\n| --- | --- |\n" + "".join(f"| {k} | {v} |\n" for k, v in rows)


def default_seed(env_id: str) -> int:
    """Where evaluation seeds start: the benchmark's first initial state on LIBERO, 1000 on ManiSkill (clear of
    the demonstration seeds, which start at 0)."""
    from roboflow4d.envs.libero import is_libero

    return 0 if is_libero(env_id) else 1000


def default_max_steps(env_id: str) -> int:
    from roboflow4d.envs.libero import STEP_BUDGETS, is_libero, parse_env_id

    return STEP_BUDGETS[parse_env_id(env_id)[0]] if is_libero(env_id) else 100


def loop_sim_backend(env_id: str, backend: str) -> str:
    """The physics an evaluation of ``env_id`` runs on, from ``--sim-backend`` (``cpu``, ``gpu`` or ``auto``:
    GPU when one is visible): ManiSkill's CPU or GPU simulator, one env per process; LIBERO always ``cpu``."""
    from roboflow4d.envs.libero import is_libero
    from roboflow4d.envs.maniskill import resolve_sim_backend

    if not is_libero(env_id):
        return resolve_sim_backend(backend)
    if backend == "gpu":
        raise RoboFlow4DError("--sim-backend gpu is ManiSkill's GPU simulator; LIBERO runs on MuJoCo (leave it out)")
    return "cpu"


def make_loop_env(env_id: str, *, episodes: int, seed: int, planner, max_steps: int, sim_backend: str = "cpu",
                  wrist: bool = False):
    """The loop environment of a ManiSkill or LIBERO env id, after checking what it can run. ``sim_backend``:
    as resolved by :func:`loop_sim_backend`; ``wrist``: frames carry the wrist camera's view (LIBERO)."""
    from roboflow4d.envs.libero import NUM_INIT_STATES, is_libero, parse_env_id

    if wrist and not is_libero(env_id):
        raise RoboFlow4DError(f"the policy reads a wrist camera; the {env_id} loop renders one camera: use a policy "
                              "trained without --set wrist_camera=true")
    if not is_libero(env_id):
        from roboflow4d.loop.maniskill import ManiSkillLoopEnv

        return ManiSkillLoopEnv(env_id, max_steps=max_steps, sim_backend=sim_backend)
    parse_env_id(env_id)
    if seed < 0 or seed + episodes > NUM_INIT_STATES:
        raise RoboFlow4DError(f"{env_id}: episodes run on the benchmark's initial states 0..{NUM_INIT_STATES - 1}; "
                              f"--seed {seed} --episodes {episodes} goes past them")
    if planner is not None and str(planner) == ORACLE:
        raise RoboFlow4DError("--planner oracle needs ManiSkill's motion planner; on LIBERO use a RoboFlow4D model")
    from roboflow4d.loop.libero import LiberoLoopEnv

    return LiberoLoopEnv(env_id, wrist=wrist)


@dataclasses.dataclass(frozen=True)
class EvalJob:
    """What every episode of one evaluation shares (picklable: worker processes rebuild the rest from it)."""

    env_id: str
    policy: str
    planner: str | None
    loop: LoopConfig
    seed: int  # the first episode's seed
    compile: bool = False
    video_dir: str | None = None
    video_episodes: int = 2
    sim_backend: str = "cpu"  # "cpu" or "gpu", as resolved by loop_sim_backend
    readout: tuple[str, ...] = ()  # key=value: how the planner's goal reader is read (--readout)
    # metres: each plan's goal moved this far (loop/ladder.py); ((atomic task, lengths), ...): one of its
    # task's lengths drawn per plan (a world model's in-loop errors)
    plan_offset: float | tuple | None = None
    plan_offset_from: str | None = None  # the results file the several lengths came from
    plan_error: bool = False  # each plan compared with the oracle's from the same state (loop/plan_error.py)
    given_goal: bool = False  # the world model given the oracle's goal in place of its reading (loop/ladder.py)
    snap_goal: bool = False  # each plan ends at the goal its FlowDiT was given (RoboFlow4D.plan's snap)
    weights: tuple[tuple[str, str], ...] = ()  # (what, SHA-256 digest) of the weights evaluated
    planner_token_file: str | None = None  # a served planner's token (never in the results)

    @classmethod
    def weights_of(cls, policy: str, planner: str | None,
                   planner_token_file: str | None = None) -> tuple[tuple[str, str], ...]:
        """The digests of the policy's and the planner's weights: results of other weights never mix (a
        served planner names its own)."""
        from roboflow4d.fileio import file_digest
        from roboflow4d.serve.client import client_for

        found = [("policy", model_folder(Path(policy), "policy_config.json") / "policy.safetensors")]
        if planner is not None and planner != ORACLE and not is_planner_url(planner):
            found.append(("planner", model_folder(Path(planner), "config.json") / "model.safetensors"))
        digests = [(what, file_digest(path)) for what, path in found if path.is_file()]
        if is_planner_url(planner):
            digests.append(("planner", client_for(planner, planner_token_file).spec.model_id))
        return tuple(digests)

    def meta(self) -> dict:
        meta = {"env": self.env_id, "policy": self.policy, "planner": self.planner, "seed": self.seed,
                "loop": dataclasses.asdict(self.loop), "compiled": self.compile}
        # another simulator gives other episodes; the CPU one is left unsaid, as in results made before the option
        if self.readout:
            meta["readout"] = list(self.readout)
        if isinstance(self.plan_offset, tuple):  # error distributions: their source, sizes and a digest
            import hashlib

            per_task = {str(task): np.asarray(values) for task, values in self.plan_offset}
            pooled = np.concatenate(list(per_task.values()))
            digest = hashlib.sha256()
            for task, values in per_task.items():
                digest.update(task.encode() + values.astype("<f8").tobytes())
            meta["plan_offset"] = {"from": self.plan_offset_from, "lengths": len(pooled),
                                   "median": float(np.median(pooled)),
                                   "per_atomic_task": {t: {"lengths": len(v), "median": float(np.median(v))}
                                                       for t, v in per_task.items()},
                                   "sha256": digest.hexdigest()}
        elif self.plan_offset is not None:
            meta["plan_offset"] = self.plan_offset
        if self.plan_error:
            meta["plan_error"] = True
        if self.given_goal:
            meta["given_goal"] = "oracle"
        if self.snap_goal:
            meta["snap_goal"] = True
        if self.weights:
            meta["weights_sha256"] = dict(self.weights)
        return meta if self.sim_backend == "cpu" else {**meta, "sim_backend": self.sim_backend}


def _part_file(out: Path, worker: int) -> Path:
    return out.with_name(f"{out.stem}.part{worker}{out.suffix}")


def _part_files(out: Path) -> list[Path]:
    return sorted(out.parent.glob(f"{out.stem}.part*{out.suffix}"))


def _finished_episodes(out: Path, meta: dict) -> dict[int, dict]:
    """Episodes already run with these settings, by seed: those of the results file and of the part files an
    interrupted ``workers > 1`` run left beside it."""
    done: dict[int, dict] = {}
    for path in [out, *_part_files(out)]:
        if not path.is_file():
            continue
        try:
            previous = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise RoboFlow4DError(f"{path} is not a results file ({err}): a copy cut short? Move it away or give "
                                  "another --out") from err
        earlier = previous.get("meta") if isinstance(previous, dict) else None
        if earlier != meta:
            earlier = earlier if isinstance(earlier, dict) else {}
            differ = ", ".join(f"{k} {earlier.get(k)!r} -> {meta.get(k)!r}" for k in sorted(set(earlier) | set(meta))
                               if earlier.get(k) != meta.get(k))
            raise RoboFlow4DError(f"{path} holds results of other settings ({differ}); use another --out")
        done.update((e["seed"], e) for e in previous["episodes"])
    return done


def _write_results(out: Path, meta: dict, done: dict[int, dict], made_by: dict | None = None) -> dict:
    episodes = [done[s] for s in sorted(done)]
    summary = summarise(episodes)
    record = {"meta": meta, "episodes": episodes, "summary": summary}
    write_json(out, {**record, "made_by": made_by} if made_by else record)
    return summary


def _settle(out: Path, meta: dict, done: dict[int, dict], made_by: dict | None = None) -> dict:
    """Write every finished episode into ``out``, then drop the part files it now holds; the summary."""
    summary = _write_results(out, meta, done, made_by)
    for path in _part_files(out):
        path.unlink()
    return summary


def _run_episodes(job: EvalJob, seeds: list[int], out: Path, done: dict[int, dict], *, progress: bool = True,
                  position: int = 0) -> None:
    """Run the episodes of ``seeds``, adding each to ``done`` and rewriting ``out`` after it."""
    import torch

    from roboflow4d.loop.adapters import PolicyExecutor, WorldModelPlanner
    from roboflow4d.model.fast import optimise_for_acting, optimise_for_planning
    from roboflow4d.model.roboflow4d import RoboFlow4D
    from roboflow4d.policy.policy import FlowPolicy
    from roboflow4d.serve.client import client_for

    torch.set_num_threads(1)  # single-sample inference and a CPU simulator: threads only contend
    fl_policy = FlowPolicy.from_pretrained(model_folder(Path(job.policy), "policy_config.json"))
    if job.compile:
        fl_policy = optimise_for_acting(fl_policy)
    if fl_policy.flow is not None and job.planner is None and position == 0:
        print("note: a flow policy without --planner acts on its no-plan token throughout")
    model = None  # loaded (or reached) before the simulator starts: a bad folder or URL is refused at once
    if is_planner_url(job.planner):
        model = client_for(job.planner, job.planner_token_file, timeout=job.loop.planner_timeout)
        model.spec  # noqa: B018 (the health check)
    elif job.planner is not None and job.planner != ORACLE:
        model = RoboFlow4D.from_pretrained(model_folder(Path(job.planner), "config.json"), readout=list(job.readout))
    env = make_loop_env(job.env_id, episodes=max(seeds) - job.seed + 1, seed=job.seed, planner=job.planner,
                        max_steps=job.loop.max_steps, sim_backend=job.sim_backend,
                        wrist=fl_policy.config.wrist_camera)
    executor = PolicyExecutor(fl_policy, instruction=env.instruction)
    world = None
    try:
        first = env.reset(seeds[0])  # the gripper's segmentation ids are known after the first reset
        if job.planner == ORACLE:
            from roboflow4d.loop.oracle import OraclePlanner

            world = OraclePlanner(job.env_id, env.link_seg_ids, num_points=fl_policy.config.num_points,
                                  num_keyframes=fl_policy.config.num_keyframes)  # each episode reseeds it
        elif model is not None:
            local = job.compile and not is_planner_url(job.planner)  # a served model is compiled by its server
            world = WorldModelPlanner(optimise_for_planning(model) if local else model, env.instruction,
                                      env.link_seg_ids, num_samples=job.loop.plan_samples, snap=job.snap_goal)
        if job.compile:  # compile now: a first plan that takes a minute would count as a planner timeout
            # (the oracle compiles nothing)
            plan = world.plan([first])[0] if isinstance(world, WorldModelPlanner) else None
            executor.act([first], plan)
        reference = None  # one oracle for --given-goal and --plan-error: the expert is solved once per episode
        if job.given_goal or job.plan_error:
            from roboflow4d.loop.oracle import OraclePlanner

            reference = OraclePlanner(job.env_id, env.link_seg_ids, num_points=world.spec.num_points,
                                      num_keyframes=world.spec.num_keyframes)
        if job.given_goal:
            from roboflow4d.loop.ladder import GivenGoalPlanner

            world = GivenGoalPlanner(world, reference, snap=job.snap_goal)
        if job.plan_offset is not None:
            from roboflow4d.loop.ladder import OffsetPlanner

            world = OffsetPlanner(world, job.plan_offset)
        if job.plan_error:
            from roboflow4d.loop.plan_error import ReferencedPlanner

            world = ReferencedPlanner(world, reference)
        label = "eval" if position == 0 else f"eval {position}"
        for episode_seed in tqdm(seeds, desc=label, disable=not progress, position=position):
            executor.reseed(episode_seed)
            if world is not None:
                world.reseed(episode_seed)
            frames = [] if job.video_dir and episode_seed - job.seed < job.video_episodes else None
            on_step = None
            if frames is not None:
                from roboflow4d.viz.rollout import draw_plan

                def on_step(step, obs, plan, frames=frames, episode_seed=episode_seed):
                    frames.append(draw_plan(obs["rgb"], plan, obs["intrinsic"], obs["extrinsic"],
                                            caption=f"{job.env_id} seed {episode_seed} step {step + 1}"))
            result = ClosedLoop(executor, world, job.loop, on_step=on_step).run(env, episode_seed)
            done[episode_seed] = result.to_dict()
            if job.plan_error:
                done[episode_seed]["plan_errors"] = world.take_errors()
            if frames:
                from roboflow4d.viz.rollout import save_gif

                save_gif(frames, Path(job.video_dir) / f"{job.env_id}_seed{episode_seed}.gif")
            _write_results(out, job.meta(), done)
    finally:
        env.close()
        if hasattr(world, "close"):
            world.close()


def _run_in_workers(job: EvalJob, seeds: list[int], out: Path, workers: int, progress: bool) -> None:
    """Split ``seeds`` into ``workers`` contiguous groups, each run by a process of its own into a part file
    (its resume point); the caller merges the part files."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    groups = [g.tolist() for g in np.array_split(np.asarray(seeds), workers) if len(g)]
    # spawn, not fork: the simulator's renderer and torch's thread pools do not survive a fork
    with ProcessPoolExecutor(len(groups), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_run_episodes, job, group, _part_file(out, w), {}, progress=progress, position=w)
                   for w, group in enumerate(groups)]
        errors = [f.exception() for f in futures]
    failed = [e for e in errors if e is not None]
    if failed:
        raise failed[0]


def _check_goal_model(planner, option: str) -> None:
    """``--given-goal`` and ``--snap-goal`` need a world model of this process that reads a goal (its FlowDiT
    takes one)."""
    if planner is None or str(planner) == ORACLE or is_planner_url(planner):
        raise RoboFlow4DError(f"{option} changes the goal of a world model in this process: give --planner "
                              "MODEL_FOLDER")
    from roboflow4d.checkpoint import read_model_meta

    folder = model_folder(Path(planner), "config.json")
    meta = read_model_meta(folder, weights_name="model.safetensors", config_name="config.json",
                           what="RoboFlow4D model")
    if not meta.get("model", {}).get("goal"):
        raise RoboFlow4DError(f"{option} works on a goal reading: {folder} reads no goal (its config has none)")


def evaluate_closed_loop(env_id: str, policy: str | Path, planner: str | Path | None, *, episodes: int,
                         seed: int, loop: LoopConfig, out: str | Path, video_dir: str | Path | None = None,
                         video_episodes: int = 2, progress: bool = True, compile: bool = False,
                         workers: int = 1, sim_backend: str = "cpu", readout: list[str] | None = None,
                         plan_offset: float | None = None, plan_offset_from: str | Path | None = None,
                         plan_error: bool = False, planner_token_file: str | Path | None = None,
                         given_goal: bool = False, snap_goal: bool = False, made_by: dict | None = None) -> dict:
    """Closed-loop episodes ``seed``, ``seed + 1``, ... (see the module docstring). ``compile``: the fast
    inference path of :mod:`roboflow4d.model.fast` for the policy and the planner (same results to float
    rounding, a minute or two of compilation before the first episode). ``workers`` > 1 runs the episodes
    in that many processes, each a contiguous block of seeds with its own simulator (every episode is
    seeded on its own, so sync-mode results do not depend on the count); each process writes a part file
    beside ``out`` after every episode, merged into ``out`` at the end (and on a re-run after a kill).
    ``sim_backend``: see :func:`loop_sim_backend`; ``readout``: ``key=value`` changes to how the planner's goal
    reader is read; ``plan_offset``: metres, each plan's goal moved that far in a random direction (the
    plan-error ladder, :mod:`roboflow4d.loop.ladder`); ``plan_offset_from``: instead, an ``eval --plan-error``
    results file whose plans' goal errors give the lengths, one drawn per plan; ``plan_error``: each plan
    compared with the oracle's from the same state (:mod:`roboflow4d.loop.plan_error`), per plan in the
    episodes and summarised; ``given_goal``: the world model is given the oracle's goal in place of its own
    reading (:class:`~roboflow4d.loop.ladder.GivenGoalPlanner`); ``snap_goal``: each plan snapped onto the goal
    its FlowDiT was given (:func:`~roboflow4d.model.goal.module.snap_to_goal`); ``planner`` may be a ``ws://`` URL of
    ``roboflow4d serve`` (its token, if it needs one, in ``planner_token_file``); ``made_by``: the command,
    machine and date of the last call (:func:`roboflow4d.fileio.provenance`), kept in the finished results
    file beside ``meta``."""
    if plan_offset_from is not None:
        from roboflow4d.loop.ladder import in_loop_goal_errors

        if plan_offset is not None:
            raise RoboFlow4DError("give --plan-offset (one length) or --plan-offset-from (a file's), not both")
        plan_offset = in_loop_goal_errors(plan_offset_from)
    if plan_offset is not None and planner is None:
        raise RoboFlow4DError("--plan-offset moves a planner's plans: give --planner (e.g. oracle)")
    if isinstance(plan_offset, (int, float)) and not plan_offset >= 0:
        raise RoboFlow4DError(f"--plan-offset is a length in metres, >= 0; got {plan_offset}")
    if plan_error and (planner is None or str(planner) == ORACLE):
        raise RoboFlow4DError("--plan-error compares a world model's plans with the oracle's: give --planner MODEL")
    for option, on in (("--given-goal", given_goal), ("--snap-goal", snap_goal)):
        if on:
            _check_goal_model(planner, option)
    if workers < 1:
        raise RoboFlow4DError(f"workers must be >= 1, got {workers}")
    if episodes < 1:
        raise RoboFlow4DError(f"--episodes must be at least 1, got {episodes}: an evaluation of no episode has "
                              "no result")
    if readout and is_planner_url(planner):
        raise RoboFlow4DError("--readout changes how a model in this process reads; a served model is read as its "
                              "server was started")
    sim_backend = loop_sim_backend(env_id, sim_backend)
    token_file = None if planner_token_file is None else str(planner_token_file)
    check_loop_models(env_id, policy, planner, planner_token_file=token_file)
    out = output_file(out)
    job = EvalJob(env_id, str(policy), str(planner) if planner else None, loop, seed, compile,
                  None if video_dir is None else str(video_dir), video_episodes, sim_backend, tuple(readout or ()),
                  plan_offset, None if plan_offset_from is None else str(plan_offset_from), plan_error,
                  given_goal, snap_goal, EvalJob.weights_of(str(policy), str(planner) if planner else None,
                                                            token_file), token_file)
    meta = job.meta()
    done = _finished_episodes(out, meta)
    if _part_files(out):  # an interrupted parallel run: its episodes move into the results file first
        _settle(out, meta, done)
    seeds = [seed + i for i in range(episodes) if seed + i not in done]
    if seeds and min(workers, len(seeds)) > 1:
        _run_in_workers(job, seeds, out, min(workers, len(seeds)), progress)
        done = _finished_episodes(out, meta)
    elif seeds:
        _run_episodes(job, seeds, out, done, progress=progress)
    summary = _settle(out, meta, done, made_by)
    with atomic_path(out.with_suffix(".md")) as tmp:
        tmp.write_text(markdown_summary(meta, summary))
    return summary
