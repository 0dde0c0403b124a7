"""``roboflow4d collect``: expert demonstrations, rendered, one file per episode.

The expert is ManiSkill's motion planner (its actions replayed with the camera), or on LIBERO the scripted
pick-and-place of :mod:`roboflow4d.envs.libero_expert` (its states rendered; :mod:`.collect_libero`).

Resumable: each seed's episode is written atomically as ``episode_<seed>.h5``, and ``collect.json`` records
which seeds were kept and which failed, so a re-run skips both and continues with the next seed. With
``workers`` > 1, worker processes (each with its own simulator) take the seeds in order; since a seed's demo
depends on the seed alone, the folder ends as one process would have left it: the first ``num_demos``
successful seeds, those tried beyond them dropped.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from roboflow4d.config import CollectConfig
from roboflow4d.data.episodes import Episode, episode_path, stack_frames, write_episode
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import TMP_SUFFIX, output_folder, write_json

MANIFEST = "collect.json"
# Settings that must match for a folder to be resumed (num_demos and max_attempts may grow).
_FIXED = ("env_id", "seed", "resolution", "control_mode", "mesh_points_per_link", "robot", "wrist")


@dataclass
class CollectReport:
    env_id: str
    kept: list[int] = field(default_factory=list)  # seeds whose episode is on disk
    failed_plan: list[int] = field(default_factory=list)  # the motion planner found no successful solution
    failed_replay: list[int] = field(default_factory=list)  # planned fine, but the rendered replay failed
    seconds: float = 0.0
    sim_backend: str = "cpu"

    def summary(self) -> str:
        tried = len(self.kept) + len(self.failed_plan) + len(self.failed_replay)
        seeds = sorted(self.kept + self.failed_plan + self.failed_replay)
        span = f"seeds {seeds[0]}..{seeds[-1]}" if seeds else "no seeds"
        return (f"{self.env_id}: kept {len(self.kept)} demos of {tried} tried ({span}); "
                f"{len(self.failed_plan)} planner failures, {len(self.failed_replay)} replay failures; "
                f"{self.seconds:.0f} s")


def _load_manifest(out_dir: Path, config: CollectConfig, overwrite: bool) -> CollectReport:
    manifest = out_dir / MANIFEST
    if overwrite:
        for p in [*out_dir.glob("episode_*.h5"), manifest]:
            p.unlink(missing_ok=True)
        return CollectReport(config.env_id)
    if not manifest.exists():
        if any(out_dir.glob("episode_*.h5")):
            raise RoboFlow4DError(f"{out_dir} holds episodes but no {MANIFEST}: use another --out or --overwrite")
        return CollectReport(config.env_id)
    data = json.loads(manifest.read_text())
    old = {**dataclasses.asdict(CollectConfig()), **data["config"]}  # settings added later take their default
    diff = [k for k in _FIXED if old[k] != getattr(config, k)]
    if diff:
        raise RoboFlow4DError(
            f"{out_dir} was collected with other settings ({', '.join(f'{k}={old.get(k)!r}' for k in diff)}): "
            "use another --out, the same settings, or --overwrite"
        )
    report = CollectReport(config.env_id, **{k: data[k] for k in ("failed_plan", "failed_replay")})
    report.seconds = float(data.get("seconds", 0.0))
    # Trust the files, not the list: a kept seed whose file vanished is collected again.
    report.kept = [s for s in data["kept"] if episode_path(out_dir, s).exists()]
    return report


def _save_manifest(out_dir: Path, config: CollectConfig, report: CollectReport) -> None:
    write_json(out_dir / MANIFEST, {"config": dataclasses.asdict(config), **dataclasses.asdict(report)})


class ManiSkillSource:
    """Demonstrations from ManiSkill's motion planner, replayed with the camera."""

    def __init__(self, config: CollectConfig):
        from roboflow4d.envs import maniskill

        self.config, self._ms = config, maniskill
        self.sim_backend = maniskill.resolve_sim_backend(config.sim_backend)
        self.planning_env = maniskill.make_env(config.env_id, render=False, sim_backend="cpu",
                                               control_mode=config.control_mode, robot=config.robot)
        self.render_env = maniskill.make_env(config.env_id, render=True, resolution=config.resolution,
                                             sim_backend=self.sim_backend, control_mode=config.control_mode,
                                             robot=config.robot, show_goal=config.show_goal)
        self.render_env.reset(seed=config.seed)
        self.gripper = maniskill.gripper_info(self.render_env, config.mesh_points_per_link, seed=0)

    def episode(self, seed: int) -> Episode | str:
        """The demo of one seed, or why there is none: "plan" or "replay"."""
        actions = self._ms.plan_demo(self.planning_env, seed)
        if actions is None:
            return "plan"
        frames, success = self._ms.replay(self.render_env, seed, actions)
        if not success[-1]:
            return "replay"
        config, gripper = self.config, self.gripper
        return Episode(
            env_id=config.env_id, seed=seed, instruction=self._ms.INSTRUCTIONS[config.env_id],
            control_mode=config.control_mode, sim_backend=self.sim_backend, links=gripper.links,
            link_seg_ids=gripper.link_seg_ids, gripper_seg_ids=gripper.gripper_seg_ids,
            frames=stack_frames(frames), mesh_points=gripper.mesh_points, actions=actions,
            success=success, config_json=json.dumps(dataclasses.asdict(config)),
        )

    def close(self) -> None:
        self.planning_env.close()
        self.render_env.close()


def _source(config: CollectConfig):
    from roboflow4d.envs.libero import is_libero

    if is_libero(config.env_id):
        from roboflow4d.data.collect_libero import LiberoSource

        return LiberoSource(config)
    if config.wrist:
        raise RoboFlow4DError(f"--wrist is LIBERO's eye-in-hand camera; {config.env_id} demos render one camera")
    return ManiSkillSource(config)


def check_collect_env(env_id: str) -> None:
    from roboflow4d.envs import libero, maniskill

    if libero.is_libero(env_id):
        libero.parse_env_id(env_id)
    else:
        maniskill.check_env_id(env_id)


def _finish(config: CollectConfig, out_dir: Path, report: CollectReport) -> None:
    """What a finished collection writes besides its episodes: on LIBERO, the official-schema file."""
    from roboflow4d.envs.libero import get_task, is_libero

    if is_libero(config.env_id):
        from roboflow4d.data.collect_libero import write_official_file

        write_official_file(out_dir, get_task(config.env_id), [episode_path(out_dir, s) for s in sorted(report.kept)])


def _record(report: CollectReport, seed: int, outcome: str) -> None:
    """A seed's outcome ("kept", or why there is no demo: "plan", "replay") into the report, in seed order."""
    {"kept": report.kept, "plan": report.failed_plan, "replay": report.failed_replay}[outcome].append(seed)
    for seeds in (report.kept, report.failed_plan, report.failed_replay):
        seeds.sort()


def _enough(config: CollectConfig, report: CollectReport) -> int | None:
    """The seed after which one process would have stopped (its ``num_demos``-th success), once every seed up
    to it has been tried; None before."""
    if len(report.kept) < config.num_demos:
        return None
    last = sorted(report.kept)[config.num_demos - 1]
    tried = set(report.kept) | set(report.failed_plan) | set(report.failed_replay)
    return last if all(s in tried for s in range(config.seed, last + 1)) else None


def _drop_beyond(out_dir: Path, report: CollectReport, last: int) -> None:
    """Forget the seeds tried beyond ``last`` (workers ran ahead of where one process stops)."""
    for seed in [s for s in report.kept if s > last]:
        episode_path(out_dir, seed).unlink(missing_ok=True)
    report.kept = [s for s in report.kept if s <= last]
    report.failed_plan = [s for s in report.failed_plan if s <= last]
    report.failed_replay = [s for s in report.failed_replay if s <= last]


def collect(config: CollectConfig, out_dir: str | Path, *, overwrite: bool = False,
            progress: bool = True, workers: int = 1) -> CollectReport:
    """Collect ``config.num_demos`` successful demos, trying seeds from ``config.seed`` upwards (``workers``
    processes at once; the same result)."""
    check_collect_env(config.env_id)
    if workers < 1:
        raise RoboFlow4DError(f"--workers must be at least 1, got {workers}")
    out_dir = Path(out_dir)
    output_folder(out_dir)
    for stale in out_dir.glob("*" + TMP_SUFFIX):  # left by an interrupted run
        stale.unlink()
    report = _load_manifest(out_dir, config, overwrite)
    done = set(report.kept) | set(report.failed_plan) | set(report.failed_replay)
    todo = [s for s in range(config.seed, config.seed + config.attempts) if s not in done]
    if len(report.kept) >= config.num_demos or not todo:
        return report
    if workers > 1:
        return _collect_in_workers(config, out_dir, report, todo, workers, progress)

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the simulators' tensors are tiny: threads only contend
    source = _source(config)
    report.sim_backend = source.sim_backend
    start = time.perf_counter() - report.seconds
    bar = tqdm(total=config.num_demos, initial=len(report.kept), desc=f"collect {config.env_id}",
               disable=not progress, unit="demo")
    try:
        for seed in todo:
            if len(report.kept) >= config.num_demos:
                break
            episode = source.episode(seed)
            if not isinstance(episode, str):
                write_episode(episode_path(out_dir, seed), episode)
                bar.update(1)
            _record(report, seed, episode if isinstance(episode, str) else "kept")
            report.seconds = time.perf_counter() - start
            _save_manifest(out_dir, config, report)
        _finish(config, out_dir, report)
    finally:
        bar.close()
        source.close()
        torch.set_num_threads(threads)
    return report


def _worker(config: CollectConfig, out_dir: Path, seeds, outcomes) -> None:
    """A worker process: demos of the seeds it takes from ``seeds`` (until None), each written atomically;
    (seed, outcome, sim backend) back on ``outcomes``, or (None, error text, None) when it fails."""
    import traceback

    import torch

    torch.set_num_threads(1)
    try:
        source = _source(config)
    except Exception:  # noqa: BLE001 (reported to the parent, which raises it)
        outcomes.put((None, traceback.format_exc(), None))
        return
    try:
        while (seed := seeds.get()) is not None:
            episode = source.episode(seed)
            if not isinstance(episode, str):
                write_episode(episode_path(out_dir, seed), episode)
            outcomes.put((seed, episode if isinstance(episode, str) else "kept", source.sim_backend))
    except Exception:  # noqa: BLE001
        outcomes.put((None, traceback.format_exc(), None))
    finally:
        source.close()


def _collect_in_workers(config: CollectConfig, out_dir: Path, report: CollectReport, todo: list[int],
                        workers: int, progress: bool) -> CollectReport:
    import multiprocessing
    import queue

    context = multiprocessing.get_context("spawn")  # the simulators' renderers do not survive a fork
    seeds, outcomes = context.Queue(), context.Queue()
    processes = [context.Process(target=_worker, args=(config, out_dir, seeds, outcomes), daemon=True)
                 for _ in range(min(workers, len(todo)))]
    for process in processes:
        process.start()
    start = time.perf_counter() - report.seconds
    bar = tqdm(total=config.num_demos, initial=min(len(report.kept), config.num_demos),
               desc=f"collect {config.env_id}", disable=not progress, unit="demo")
    waiting, upcoming = 0, iter(todo)
    try:
        while True:
            while waiting < len(processes) and _enough(config, report) is None \
                    and (seed := next(upcoming, None)) is not None:
                seeds.put(seed)
                waiting += 1
            if waiting == 0:
                break
            try:
                seed, outcome, backend = outcomes.get(timeout=10)
            except queue.Empty:
                if not all(p.is_alive() for p in processes):
                    raise RoboFlow4DError("a collect worker died (out of memory?): re-run the command to "
                                          "resume") from None
                continue
            if seed is None:
                raise RoboFlow4DError(f"a collect worker failed:\n{outcome}")
            waiting -= 1
            report.sim_backend = backend
            _record(report, seed, outcome)
            bar.update(outcome == "kept" and len(report.kept) <= config.num_demos)
            report.seconds = time.perf_counter() - start
            _save_manifest(out_dir, config, report)
        last = _enough(config, report)
        if last is not None:
            _drop_beyond(out_dir, report, last)
            _save_manifest(out_dir, config, report)
        _finish(config, out_dir, report)
    finally:
        bar.close()
        for _ in processes:
            seeds.put(None)
        for process in processes:
            process.join(timeout=30)
            if process.is_alive():
                process.terminate()
    return report
