"""The reproduction's stages: the commands of each, their settings, and their records (see the package's
docstring)."""


from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from roboflow4d.fileio import to_jsonable, write_json
from roboflow4d.model.config import preset
from roboflow4d.recipes import TEST_DEMOS, TEST_SEED, recipe_of_task

# the step budget of an episode: ManiSkill's baselines give 100 steps to end-effector-delta policies; our
# demonstrations use joint-position control and take up to 80 / 99 / 131 steps, so Pick and Stack get more
STEP_BUDGETS = {"PushCube-v1": 100, "PickCube-v1": 150, "StackCube-v1": 200}


@dataclass(frozen=True)
class ReproduceConfig:
    tasks: tuple[str, ...] = ("PushCube-v1", "PickCube-v1", "StackCube-v1")
    policies: tuple[str, ...] = ("dp", "dit")
    flows: tuple[str, ...] = ("none", "model", "oracle")
    demos: int = 100
    world_steps: int = 3000
    policy_steps: int = 1500
    episodes: int = 50
    eval_seed: int = 1000  # episode i runs on seed eval_seed + i, the same for every arm
    seed: int = 0
    threads: int = 2
    workers: int = 1  # processes per closed-loop evaluation, each with its own simulator
    # The plan arms' loop rule: a new plan every this many whole action chunks (None: per atomic task, the
    # paper's rule). Every chunk keeps the plans as fresh as in training (at most 8 steps old): with exact
    # plans it lifted PickCube's dit from 14 to 26 of 50 and took PushCube's from 38 back to 45 (base 47)
    # (docs/results/maniskill/TASK/plan_timing.json).
    plan_every: int | None = 1
    # What the model arm's policy learns on: "oracle", exact flows (the oracle arm's own policy, run on the
    # world model's plans), or "model", the frozen world model's plans (the paper's protocol). On PickCube's
    # development seeds the policy trained on exact flows used plans better (dit: 6 against 3 of 50 on the
    # model's plans, 25 against 12 on exact plans; PickCube-v1/diagnostics.md).
    plan_policy: str = "oracle"
    ablation_task: str = "PushCube-v1"  # the fast/slow ratio r ablation runs here, with dp and model plans
    # r: whole action chunks executed per plan, beside the table's rule and the per-atomic-task rule; counted in
    # control steps, r < the chunk length would cut every chunk short (PushCube-v1/diagnostics.md)
    ratios: tuple[int, ...] = (4, 2, 1)
    # the plan-error ladder: the oracle arm's policy acting on oracle plans whose goal is moved by a random
    # offset of each length (metres, loop/ladder.py); it says how accurate a planner must be to pay
    ladder_task: str = "PickCube-v1"
    ladder_policy: str = "dit"
    ladder_offsets: tuple[float, ...] = (0.0, 0.01, 0.02, 0.04, 0.08)
    # development seeds per rung, from eval_seed: on 50, the 8 cm rung's drop from exact plans (25 -> 17 of 50,
    # 13 pairs lost against 5 won) left McNemar's p at 0.10, too few pairs to tell a policy that uses its plans
    # from one that ignores them
    ladder_episodes: int = 100
    # The sealed table, measured once at the end (--sealed): episodes on seeds no choice saw, paired across
    # arms; each task's headline policy (named before the sealed run) with its base and plan arms trained
    # with every training seed, the other policy's arms with the first.
    sealed: bool = False
    sealed_seed: int = 20000
    sealed_episodes: int = 100
    headline: tuple[tuple[str, str], ...] = (("PushCube-v1", "dit"), ("PickCube-v1", "dit"), ("StackCube-v1", "dit"))
    training_seeds: tuple[int, ...] = (0, 1, 2)

    def headline_policy(self, task: str) -> str | None:
        return dict(self.headline).get(task)


@dataclass
class Stage:
    task: str
    name: str
    commands: list[list[str]]
    artifact: Path  # exists when the stage's outputs are on this machine
    result_file: Path  # the JSON summary the record keeps
    needs: list[Stage] = dataclasses.field(default_factory=list)
    # what else decides the result beyond the command line (the world model's preset): a change re-runs it
    defaults: dict = dataclasses.field(default_factory=dict)
    # the file or folder the stage writes: kept for a resumed run with the same settings, moved aside otherwise
    output: Path | None = None

    def settings(self, work: Path) -> dict:
        """What the stage depends on: its commands (with the work folder abstracted), its defaults, and its
        inputs' settings."""
        commands = [[a.replace(str(work), "WORK") for a in _without_speed_options(c)] for c in self.commands]
        settings = {"commands": commands, "needs": {s.name: s.settings(work) for s in self.needs}}
        return {**settings, "defaults": self.defaults} if self.defaults else settings


def same_settings(recorded: dict | None, current: dict) -> bool:
    """Whether settings read from a record or marker are ``current``. A world-model preset is compared as the
    current version of its config (:meth:`~roboflow4d.model.config.ModelConfig.from_dict` migrates older
    ones, and an option it lacks takes its default), so a config change that rebuilds the same model re-runs
    nothing. Likewise a command written before the driver spelled out an option (:data:`IMPLICIT_OPTIONS`)
    means its old value."""
    return recorded is not None and _normalised(recorded) == _normalised(current)


# Options whose default changed after records were made with them unwritten, at the value those records
# used: the driver now writes them out, and a command without one is the same command as with this value.
# A value may depend on the command: eval-policy wrote into its --run folder until it had to be told to.
IMPLICIT_OPTIONS = {"make-flows": {"--query-frame": "first"},
                    "eval-policy": {"--out": lambda command: f"{option_value(command, '--run')}/eval_val.json"}}


def option_value(command: list[str], option: str) -> str | None:
    """The value given to ``option`` in ``command``, or None where it is not given."""
    return command[command.index(option) + 1] if option in command[:-1] else None


def _without_option(command: list[str], option: str, value: str | None = None) -> list[str]:
    """``command`` without ``option`` and its value (only where the value is ``value``, when given)."""
    if option not in command[:-1]:
        return command
    i = command.index(option)
    return command if value is not None and command[i + 1] != value else command[:i] + command[i + 2:]


def _without_implicit_options(command: list[str]) -> list[str]:
    for option, value in IMPLICIT_OPTIONS.get(command[0] if command else "", {}).items():
        command = _without_option(command, option, value(command) if callable(value) else value)
    return command


def _normalised(settings: dict) -> dict:
    from roboflow4d.model.config import ModelConfig

    out = dict(settings)
    preset_dict = settings.get("defaults", {}).get("preset")
    if isinstance(preset_dict, dict):  # of any config version: ModelConfig.from_dict migrates it
        full = to_jsonable(dataclasses.asdict(ModelConfig.from_dict(preset_dict)))
        out["defaults"] = {**settings["defaults"], "preset": full}
    if "commands" in settings:
        out["commands"] = [_without_implicit_options(list(c)) for c in settings["commands"]]
    out["needs"] = {name: _normalised(need) for name, need in settings.get("needs", {}).items()}
    return out


SPEED_OPTIONS = ("--threads", "--workers")  # they change how fast a stage runs, not its results


def _without_speed_options(command: list[str]) -> list[str]:
    """Another machine's thread or worker count must not re-run a stage."""
    for option in SPEED_OPTIONS:
        command = _without_option(command, option)
    return command


# Fixes of what a task's demo frames show, made after records were: each re-runs the task's stages. PickCube's
# goal sphere, hidden by the task and shown by make_env, was hidden again by the scene rebuild of each replay
# (its demos of 2026-12-19 lack it; reset_in_fresh_scene shows it again).
FRAME_FIXES = {"PickCube-v1": {"frames": "goal markers shown after each scene rebuild"}}


def plan_stages(config: ReproduceConfig, task: str, work: Path) -> list[Stage]:
    """Every stage of one task, dependencies first."""
    root = work / task
    demos, flows, world = root / "demos", root / "flows.h5", root / "world"
    threads = ["--threads", str(config.threads)]
    collect = _collect_stage(task, "collect", config.demos, config.seed, demos, config.workers)
    # the reproduction's flow files keep the points of each episode's first frame (its records were made so)
    make_flows = Stage(task, "flows", [["make-flows", "--demos", str(demos), "--out", str(flows),
                                        "--query-frame", "first"]],
                       flows, root / "flows_summary.json", [collect], output=flows)
    world_stages, train_world, plan_flows = _world_stages(config, task, root, collect, make_flows)
    stages = [collect, make_flows, *world_stages]
    evaluations: dict[str, Stage] = {}
    trainings: dict[str, Stage] = {}

    def training(policy: str, trained_on: str) -> Stage:
        """The policy trained on ``trained_on`` flows ("none", "oracle" or "model"), made once per task."""
        name = f"{policy}-{trained_on}"
        if name not in trainings:
            run = root / "policy" / name
            source = {"none": "none", "oracle": "oracle"}.get(trained_on, f"model:{world / 'model'}")
            policy_flows = plan_flows if trained_on == "model" else make_flows  # plans: the world model's settings
            trainings[name] = Stage(task, f"policy-{name}", [
                ["train-policy", "--demos", str(demos), "--flows", str(policy_flows.artifact), "--policy", policy,
                 "--flow", source,
                 "--steps", str(config.policy_steps), "--batch-size", "64", "--seed", str(config.seed),
                 "--out", str(run), *threads],
                ["eval-policy", "--run", str(run), "--out", str(run / "eval_val.json")],
            ], run / "model" / "policy.safetensors", run / "eval_val.json",
                [policy_flows] + ([train_world] if trained_on == "model" else []), output=run)
            stages.append(trainings[name])
        return trainings[name]

    snap = _reads_a_goal(task)
    for policy in config.policies:
        for flow in config.flows:
            arm = f"{policy}-{flow}"
            train = training(policy, config.plan_policy if flow == "model" else flow)
            out = root / "eval" / f"{arm}.json"
            planner = {"none": [], "oracle": ["--planner", "oracle"]}.get(flow, ["--planner", str(world / "model")])
            # the world model's plans are each compared with the oracle's from the same state (plan error); a
            # world model that reads a goal has its plans end there (eval --snap-goal: the FlowDiT alone ends
            # them centimetres from the goal it is given; PickCube-v1/diagnostics.md)
            measured = (["--plan-error"] + (["--snap-goal"] if snap else [])) if flow == "model" else []
            core = ["eval", "--env", task, "--policy", str(train.output), *planner, "--episodes", str(config.episodes),
                    "--seed", str(config.eval_seed), "--max-steps", str(STEP_BUDGETS.get(task, 100)), "--out",
                    str(out), "--workers", str(config.workers), *measured]
            rule = loop_rule(config.plan_every) if flow != "none" else []
            evaluate = Stage(task, f"eval-{arm}", [[*core, *rule]], out, out,
                             [train] + ([train_world] if flow == "model" else []), output=out)
            stages.append(evaluate)
            evaluations[arm] = evaluate
            if task == config.ladder_task and arm == f"{config.ladder_policy}-oracle":
                stages += ladder_stages(evaluate, root, train, config.ladder_offsets,
                                        evaluations.get(f"{config.ladder_policy}-model"), config.ladder_episodes)
            if task == config.ablation_task and arm == "dp-model":
                for r in ablated_ratios(config):
                    name = f"eval-{arm}-" + (f"r{r}" if r else "atomic")
                    out_r = root / "eval" / f"{name.removeprefix('eval-')}.json"
                    command = [c if c != str(out) else str(out_r) for c in core]
                    stages.append(Stage(task, name, [[*command, *loop_rule(r)]], out_r, out_r, evaluate.needs,
                                        output=out_r))
    if config.sealed:
        stages += sealed_stages(config, task, root, stages)
    return stages


def loop_rule(every: int | None) -> list[str]:
    """eval's options for a new plan every ``every`` whole action chunks (None: per atomic task, its default)."""
    return [] if every is None else ["--replan", "every", "--replan-every", str(every), "--replan-unit", "chunk"]


def ablated_ratios(config: ReproduceConfig) -> list[int | None]:
    """The ratio ablation's rules beside the table's own: each r of ``ratios``, and the per-atomic-task rule."""
    return [r for r in (*config.ratios, None) if r != config.plan_every]


SEALED_PREFIX = "sealed-"


def sealed_stages(config: ReproduceConfig, task: str, root: Path, planned: list[Stage]) -> list[Stage]:
    """The sealed table's stages: each arm's evaluation on ``sealed_episodes`` seeds from ``sealed_seed``, and
    for the headline policy's base and plan arms, a policy trained with each further training seed and its
    sealed evaluation (``policy-P-F-seedS``, ``sealed-P-F-seedS``). Every run is listed in the task's ledger."""
    by_name = {s.name: s for s in planned}
    headline = config.headline_policy(task)
    out_stages = []
    seeded: dict[str, Stage] = {}
    for policy in config.policies:
        for flow in config.flows:
            arm = f"{policy}-{flow}"
            seeds = config.training_seeds if policy == headline and flow in ("none", "model") else (config.seed,)
            for seed in seeds:
                train = policy_stage(by_name, policy, flow)
                suffix = "" if seed == config.seed else f"-seed{seed}"
                name = f"{train.name}{suffix}"
                if suffix and name not in seeded:  # the same training with another seed, into its own folder
                    run = train.output.with_name(f"{train.output.name}{suffix}")
                    commands = [_with_value(_with_value(c, "--seed", str(seed)), "--out", str(run))
                                if c[0] == "train-policy" else _with_value(c, "--run", str(run))
                                for c in train.commands]
                    commands = [_with_value(c, "--out", str(run / "eval_val.json")) if c[0] == "eval-policy" else c
                                for c in commands]
                    seeded[name] = Stage(task, name, commands, run / "model" / "policy.safetensors",
                                         run / "eval_val.json", train.needs, output=run)
                    out_stages.append(seeded[name])
                train = seeded.get(name, train)
                development = by_name[f"eval-{arm}"].commands[0]
                out = root / "eval" / f"{SEALED_PREFIX}{arm}{suffix}.json"
                command = _with_value(_with_value(_with_value(development, "--seed", str(config.sealed_seed)),
                                                  "--episodes", str(config.sealed_episodes)), "--out", str(out))
                command = _with_value(command, "--policy", str(train.output))
                out_stages.append(Stage(task, f"{SEALED_PREFIX}{arm}{suffix}", [command], out, out,
                                        [train, *by_name[f"eval-{arm}"].needs[1:]], output=out))
    return out_stages


def _reads_a_goal(task: str) -> bool:
    """Whether the task's world model (its recipe's preset) reads a goal (``ModelConfig.goal``)."""
    recipe = recipe_of_task(task)
    return recipe is not None and preset(recipe.preset).goal is not None


def policy_stage(stages: dict[str, Stage], policy: str, flow: str) -> Stage:
    """The training stage of the policy that arm ``policy``-``flow`` runs (:attr:`ReproduceConfig.plan_policy`:
    the model arm may run the oracle arm's policy)."""
    return stages[f"eval-{policy}-{flow}"].needs[0]


def _with_value(command: list[str], option: str, value: str) -> list[str]:
    """``command`` with ``option``'s value replaced (the option must be there)."""
    i = command.index(option)
    return [*command[:i + 1], value, *command[i + 2:]]


def _world_stages(config: ReproduceConfig, task: str, root: Path, collect: Stage,
                  make_flows: Stage) -> tuple[list[Stage], Stage, Stage]:
    """The stages of a task's world model: its named recipe (:mod:`roboflow4d.recipes`) from its own demos,
    evaluated on the held-out split and on the sealed test file; a task without a recipe gets the plain
    ``cpu-tiny`` preset on the policies' flows. Returns the stages, the training stage, and the stage of the
    flow file the model arm's policies learn the world model's plans on (made with the model's history)."""
    threads = ["--threads", str(config.threads)]
    world = root / "world"
    recipe = recipe_of_task(task)
    if recipe is None:
        flows = make_flows.artifact
        train_world = Stage(task, "world", [
            ["train-flow", "--flows", str(flows), "--out", str(world), "--steps", str(config.world_steps),
             "--seed", str(config.seed), *threads],
            ["eval-flow", "--model", str(world / "model"), "--flows", str(flows), "--out",
             str(world / "eval_val.json")],
        ], world / "model" / "model.safetensors", world / "eval_val.json", [make_flows],
            defaults={"preset": to_jsonable(dataclasses.asdict(preset("cpu-tiny")))}, output=world)
        return [train_world], train_world, make_flows
    stages = []
    demos = collect
    if recipe.demos != config.demos:  # a world model may learn from more demos of the task than the policies
        demos = _collect_stage(task, "world-demos", recipe.demos, config.seed, root / "world-demos",
                               config.workers)
        stages.append(demos)
    flows = _make_flows_stage(task, "world-flows", demos, root / "world-flows.h5", recipe.flow_args)
    stages.append(flows)
    views = []
    for goal_views in recipe.goal_views:
        out = root / f"world-views-{goal_views.frame}.h5"
        views.append(Stage(task, f"world-views-{goal_views.frame}", [
            ["goal-views", "--flows", str(flows.artifact), "--demos", str(demos.output), "--views",
             str(goal_views.views), "--seed", "0", "--frame", goal_views.frame, "--out", str(out)]],
            out, out.with_suffix(".json"), [flows, demos], output=out))
    view_args = [a for v in views for a in ("--start-views" if v.name.endswith("carry") else "--goal-views",
                                               str(v.artifact))]
    train_world = Stage(task, "world", [
        ["train-flow", "--flows", str(flows.artifact), "--preset", recipe.preset, "--steps", str(recipe.steps),
         "--batch-size", str(recipe.batch_size), *view_args, "--seed", str(config.seed), "--out", str(world),
         *threads],
        ["eval-flow", "--model", str(world / "model"), "--flows", str(flows.artifact), "--split", "val",
         "--out", str(world / "eval_val.json")],
    ], world / "model" / "model.safetensors", world / "eval_val.json", [flows, *views],
        defaults={"recipe": recipe.name, "preset": to_jsonable(dataclasses.asdict(preset(recipe.preset)))},
        output=world)
    test_demos = _collect_stage(task, "test-demos", TEST_DEMOS, TEST_SEED, root / "test-demos", config.workers)
    test_flows = _make_flows_stage(task, "test-flows", test_demos, root / "test-flows.h5", (*recipe.flow_args,
                                                                                              "--test"))
    out = root / "world-test.json"
    world_test = Stage(task, "world-test", [
        ["eval-flow", "--model", str(world / "model"), "--flows", str(test_flows.artifact), "--split", "test",
         "--train-flows", str(flows.artifact), "--out", str(out)]], out, out, [train_world, test_flows], output=out)
    stages += [*views, train_world, test_demos, test_flows, world_test]
    plan_flows = make_flows
    if recipe.first_frame and config.plan_policy == "model":
        # the policies' demos with the model's history (its oldest frame the episode's first), for a policy
        # that learns the world model's plans
        plan_flows = _make_flows_stage(task, "plan-flows", collect, root / "plan-flows.h5",
                                       ("--query-frame", "first", "--first-frame"))
        stages.append(plan_flows)
    return stages, train_world, plan_flows


def _collect_stage(task: str, name: str, demos: int, seed: int, out: Path, workers: int = 1) -> Stage:
    """Collecting ``demos`` demos from ``seed`` (in ``workers`` processes, the same demos); a fix of the task's
    frames (:data:`FRAME_FIXES`) re-runs it."""
    return Stage(task, name, [["collect", "--env", task, "--num-demos", str(demos), "--seed", str(seed),
                               "--out", str(out), "--workers", str(workers)]],
                 out / "collect.json", out / "collect.json", output=out, defaults=FRAME_FIXES.get(task, {}))


def _make_flows_stage(task: str, name: str, demos: Stage, out: Path, args: tuple[str, ...]) -> Stage:
    return Stage(task, name, [["make-flows", "--demos", str(demos.output), "--out", str(out), *args]], out,
                 out.with_name(out.stem + "_summary.json"), [demos], output=out)


def ladder_stages(oracle_eval: Stage, root: Path, train: Stage, offsets: tuple[float, ...],
                  model_eval: Stage | None = None, episodes: int | None = None) -> list[Stage]:
    """The rungs of the plan-error ladder: ``oracle_eval``'s command (on ``episodes`` seeds, default its own)
    with its plans' goal moved by each offset, and (given the same policy's evaluation with the world model's
    plans) by lengths drawn from the world model's own in-loop goal errors, ``ladder-P-model``."""
    rungs = []
    arm = oracle_eval.name.removeprefix("eval-").removesuffix("-oracle")

    def rung(name: str, option: list[str], needs: list[Stage]) -> Stage:
        out = root / "eval" / f"{name}.json"
        command = [c if c != str(oracle_eval.output) else str(out) for c in oracle_eval.commands[0]]
        if episodes is not None:
            command[command.index("--episodes") + 1] = str(episodes)
        return Stage(oracle_eval.task, name, [[*command, *option]], out, out, needs, output=out)

    for offset in offsets:
        rungs.append(rung(f"ladder-{arm}-{round(offset * 100)}cm", ["--plan-offset", str(offset)], [train]))
    if model_eval is not None:
        rungs.append(rung(f"ladder-{arm}-model", ["--plan-offset-from", str(model_eval.output)], [train, model_eval]))
    return rungs


def ledger_path(results: Path, task: str) -> Path:
    """The task's list of every run on the sealed seeds (:func:`roboflow4d.reproduce.driver.add_to_ledger`)."""
    return Path(results) / task / "sealed_ledger.json"


def record_path(results: Path, stage: Stage) -> Path:
    return results / stage.task / f"{stage.name}.json"


def current_record(results: Path, stage: Stage, work: Path) -> dict | None:
    """The stage's record, if it was made with the stage's settings of now."""
    path = record_path(results, stage)
    if not path.exists():
        return None
    record = json.loads(path.read_text())
    return record if same_settings(record.get("settings"), stage.settings(work)) else None


def portable(value, work: Path):
    """``value`` with the work folder's path written as ``WORK`` in every string: records hold no machine path."""
    if isinstance(value, str):
        return value.replace(str(work), "WORK")
    if isinstance(value, dict):
        return {k: portable(v, work) for k, v in value.items()}
    if isinstance(value, list):
        return [portable(v, work) for v in value]
    return value


def _small(result: dict) -> dict:
    """What a record keeps of a result file: per-episode results without their TCP paths."""
    if "episodes" in result and isinstance(result["episodes"], list):  # an eval: the stage's record says who made it
        episodes = [{k: v for k, v in e.items() if k != "tcp_path"} for e in result["episodes"]]
        return {**{k: v for k, v in result.items() if k != "made_by"}, "episodes": episodes}
    if "kept" in result:  # collect.json
        return {k: result[k] for k in ("env_id", "kept", "failed_plan", "failed_replay") if k in result}
    return result


def _flows_summary(flows: Path, out: Path) -> None:
    import h5py
    import numpy as np

    from roboflow4d.data.flow_file import SPLITS

    with h5py.File(flows, "r") as f:
        split = np.asarray(f["split"])
        counts = {name: int((split == code).sum()) for name, code in SPLITS.items() if (split == code).any()}
        write_json(out, {"samples": int(len(split)), "episodes": int(len(f["episode_names"])),
                         "split": counts or {"train": 0}})


def _views_summary(views: Path, out: Path) -> None:
    import h5py

    with h5py.File(views, "r") as f:
        write_json(out, {"episodes": len(f["episodes"])})


def _marker(output: Path) -> Path:
    """Beside a stage's output, from its start until it finishes: the settings it was started with. While it
    is there the output is incomplete (running, or interrupted), however finished its files may look."""
    return output.with_name(output.name + ".stage.json")


def _unfinished(stage: Stage) -> bool:
    return stage.output is not None and _marker(stage.output).exists()


def claim_output(stage: Stage, work: Path, log=print) -> None:
    """Make ``stage.output`` safe to (re)start into. Outputs of an interrupted run with the same settings stay,
    so the command resumes; outputs made with other settings, by hand, or by a finished run whose record is
    gone are moved aside, never deleted, so the new run neither refuses them nor resumes from them."""
    output = stage.output
    if output is None:
        return
    marker = _marker(output)
    settings = stage.settings(work)
    # an eval's part files (``OUT.partW.json``, beside OUT while its workers run) belong to the output
    parts = sorted(output.parent.glob(f"{output.stem}.part*{output.suffix}")) if output.suffix else []
    if output.exists() or parts:
        same = marker.is_file() and same_settings(json.loads(marker.read_text()), settings)
        if same:
            return
        stamp = time.strftime('%Y%m%d-%H%M%S')
        for path in [output, *parts] if output.exists() else parts:
            aside = path.with_name(f"{path.name}.earlier-{stamp}")
            path.rename(aside)
            log(f"[{stage.task}] {stage.name}: {path.name} was made with other settings, moved to {aside.name}")
    write_json(marker, settings)


