"""The report of ``roboflow4d reproduce``: ``docs/results/maniskill.md``, written from the stage records alone.

Success per arm with Wilson intervals, each flow arm against its base policy on the same seeds (exact
McNemar test), the fast/slow ratio ablation, how far the episodes got, the records' notes, and the records
made with earlier settings (kept, out of the tables)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from roboflow4d.evaluate.stats import format_p
from roboflow4d.reproduce.stages import (
    SEALED_PREFIX,
    STEP_BUDGETS,
    ReproduceConfig,
    current_record,
    ledger_path,
    option_value,
    plan_stages,
    policy_stage,
    record_path,
    same_settings,
)

PAPER = {  # the paper's ManiSkill3 table, success %
    ("dp", "none"): {"PushCube-v1": 31, "PickCube-v1": 3, "StackCube-v1": 3},
    ("dp", "model"): {"PushCube-v1": 41, "PickCube-v1": 13, "StackCube-v1": 12},
    ("dit", "none"): {"PushCube-v1": 32, "PickCube-v1": 4, "StackCube-v1": 2},
    ("dit", "model"): {"PushCube-v1": 45, "PickCube-v1": 14, "StackCube-v1": 12},
}


def _successes(record: dict) -> dict[int, bool]:
    return {e["seed"]: bool(e["success"]) for e in record["result"]["episodes"]}


def report_rows(config: ReproduceConfig, work: Path, results: Path) -> list[dict]:
    from roboflow4d.evaluate.stats import paired_comparison, wilson_interval

    rows = []
    for task in config.tasks:
        stages = {s.name: s for s in plan_stages(config, task, work)}
        for policy in config.policies:
            base = current_record(results, stages[f"eval-{policy}-none"], work)
            for flow in config.flows:
                record = current_record(results, stages[f"eval-{policy}-{flow}"], work)
                row = {"task": task, "policy": policy, "flow": flow, "paper": PAPER.get((policy, flow), {}).get(task)}
                if record is not None:
                    wins = _successes(record)
                    k, n = sum(wins.values()), len(wins)
                    summary = record["result"]["summary"]
                    row.update(successes=k, episodes=n, rate=k / n, wilson=wilson_interval(k, n),
                               planner_ms=summary["planner_latency_s"]["median"],
                               policy_ms=summary["policy_latency_s"]["median"], hours=record["seconds"] / 3600,
                               milestones=summary.get("milestones") or {},
                               plan_error=summary.get("plan_error") or {})
                    train = current_record(results, policy_stage(stages, policy, flow), work)
                    if train is not None:
                        row.update(val_mse=train["result"]["mse"], train_hours=train["seconds"] / 3600)
                    if flow != "none" and base is not None:
                        row["paired"] = paired_comparison(_successes(base), wins)
                rows.append(row)
    return rows


def world_rows(config: ReproduceConfig, work: Path, results: Path) -> list[dict]:
    """Each task's world model: its recipe, and its horizon error beside the static baseline on the held-out
    split (what choices were made on) and on the sealed test file."""
    from roboflow4d.recipes import recipe_of_task

    rows = []
    for task in config.tasks:
        stages = {s.name: s for s in plan_stages(config, task, work)}
        recipe = recipe_of_task(task)
        row = {"task": task, "recipe": recipe.name if recipe else "cpu-tiny",
               "demos": recipe.demos if recipe else config.demos}
        for split, name in (("val", "world"), ("test", "world-test")):
            if name not in stages:  # the plain world model has no sealed test stage
                row[split] = "-"
                continue
            record = current_record(results, stages[name], work)
            if record is not None:
                result = record["result"]
                row[split] = {"model": result["horizon_l2"], "static": result["static"]["horizon_l2"],
                              "samples": result.get("samples")}
        rows.append(row)
    return rows


def sealed_rows(config: ReproduceConfig, work: Path, results: Path) -> list[dict]:
    """The sealed table: per task and arm, each training seed's successes on the sealed seeds, their mean and
    sd, and the pairs pooled over training seeds against the base arm of the same seeds (McNemar); with the
    number of earlier runs of the same stages in the ledger."""
    import statistics

    from roboflow4d.evaluate.stats import paired_comparison

    if not config.sealed:
        return []
    rows = []
    for task in config.tasks:
        stages = {s.name: s for s in plan_stages(config, task, work) if s.name.startswith(SEALED_PREFIX)}
        ledger = ledger_path(results, task)
        runs = json.loads(ledger.read_text())["runs"] if ledger.is_file() else []
        arms: dict[tuple[str, str], dict[str, dict | None]] = {}
        for name, stage in stages.items():
            arm, _, seed = name.removeprefix(SEALED_PREFIX).partition("-seed")
            policy, flow = arm.split("-", 1)
            arms.setdefault((policy, flow), {})[seed or str(config.seed)] = current_record(results, stage, work)
        for (policy, flow), by_seed in arms.items():
            row = {"task": task, "policy": policy, "flow": flow, "seeds": {}, "earlier": 0}
            for seed, record in by_seed.items():
                name = f"{SEALED_PREFIX}{policy}-{flow}" + ("" if seed == str(config.seed) else f"-seed{seed}")
                row["earlier"] += max(0, sum(r["stage"] == name for r in runs) - 1)
                if record is not None:
                    row["seeds"][seed] = _successes(record)
            rates = [sum(w.values()) / len(w) for w in row["seeds"].values()]
            if rates:
                row.update(mean=statistics.fmean(rates), sd=statistics.stdev(rates) if len(rates) > 1 else None)
            base = arms.get((policy, "none"), {})
            if flow != "none":
                shared = [seed for seed in row["seeds"] if base.get(seed) is not None]
                if shared:  # episode pairs keyed by training seed and episode seed
                    ours = {f"{s}:{e}": w for s in shared for e, w in row["seeds"][s].items()}
                    theirs = {f"{s}:{e}": w for s in shared for e, w in _successes(base[s]).items()}
                    row["paired"] = paired_comparison(theirs, ours)
            rows.append(row)
    return rows


def _world_cell(cell: dict | str | None) -> str:
    if cell is None:
        return "not yet run"
    if isinstance(cell, str):
        return cell
    return (f"{cell['model'] * 100:.2f} cm ({cell['static'] * 100:.2f} cm), 1/{cell['static'] / cell['model']:.1f}"
            + (f", {cell['samples']} samples" if cell.get("samples") else ""))


def _paired_row(record: dict | None, baseline: dict | None) -> dict:
    """Success of one evaluation record, with its Wilson interval, plans per episode and, given the record
    of the arm it is compared with on the same seeds, the McNemar comparison."""
    from roboflow4d.evaluate.stats import paired_comparison, wilson_interval

    if record is None:
        return {}
    wins = _successes(record)
    k, n = sum(wins.values()), len(wins)
    row = {"successes": k, "episodes": n, "rate": k / n, "wilson": wilson_interval(k, n),
           "plans": record["result"]["summary"]["planner_calls_per_episode"]}
    if baseline is not None and baseline is not record:
        row["paired"] = paired_comparison(_successes(baseline), wins)
    return row


def ratio_rows(config: ReproduceConfig, work: Path, results: Path) -> list[dict]:
    """The r ablation: the table's own rule first, then each other ratio and the per-atomic-task rule, each
    paired against the first."""
    from roboflow4d.reproduce.stages import ablated_ratios

    if config.ablation_task not in config.tasks or "dp" not in config.policies or "model" not in config.flows:
        return []
    stages = {s.name: s for s in plan_stages(config, config.ablation_task, work)}
    main = current_record(results, stages["eval-dp-model"], work)
    own = f"{config.plan_every} (the table's rule)" if config.plan_every else "atomic (the table's rule)"
    rules = [(own, "eval-dp-model")] + [(str(r) if r else "atomic", f"eval-dp-model-{f'r{r}' if r else 'atomic'}")
                                        for r in ablated_ratios(config)]
    return [{"r": label, **_paired_row(current_record(results, stages[name], work), main)} for label, name in rules]


def ladder_rows(config: ReproduceConfig, work: Path, results: Path) -> list[dict]:
    """The plan-error ladder: one row per goal offset, each paired against the exact plans (offset 0)."""
    if config.ladder_task not in config.tasks or config.ladder_policy not in config.policies \
            or "oracle" not in config.flows:
        return []
    stages = {s.name: s for s in plan_stages(config, config.ladder_task, work)}
    names = [(r, f"ladder-{config.ladder_policy}-{round(r * 100)}cm") for r in config.ladder_offsets]
    records = {r: current_record(results, stages[name], work) for r, name in names}
    exact = records.get(0.0)
    rows = [{"offset_cm": r * 100, **_paired_row(records[r], exact)} for r, _ in names]
    model = stages.get(f"ladder-{config.ladder_policy}-model")
    record = None if model is None else current_record(results, model, work)
    if model is not None:  # the world model's own in-loop goal errors, one drawn per plan (per atomic task)
        offset = None if record is None else record["result"]["meta"]["plan_offset"]
        rows.append({"offset_cm": None if offset is None else offset["median"] * 100, "in_loop": True,
                     "per_task_cm": {} if offset is None else {t: v["median"] * 100 for t, v in
                                                              offset.get("per_atomic_task", {}).items()},
                     **_paired_row(record, exact)})
    return rows


def _ladder_label(row: dict) -> str:
    if not row.get("in_loop"):
        return f"{row['offset_cm']:g} cm"
    if row.get("per_task_cm"):
        tasks = " / ".join(f"{v:.1f}" for _, v in sorted(row["per_task_cm"].items()))
        return f"the world model's in-loop errors, per atomic task (medians {tasks} cm)"
    median = "" if row["offset_cm"] is None else f", median {row['offset_cm']:.1f} cm"
    return f"the world model's in-loop errors{median}"


def _paired_cell(row: dict) -> str:
    if "paired" not in row:
        return "-"
    p = row["paired"]
    return f"+{p['only_b']} / -{p['only_a']} ({format_p(p['p_value'])})"


def plot_ladder(rows: list[dict], task: str, policy: str, out: Path) -> Path | None:
    """Success against the goal offset, with 95% Wilson intervals (PNG); None while no rung has run."""
    done = [r for r in rows if "successes" in r]
    if not done:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from roboflow4d.fileio import atomic_path

    def errorbar(rows, **style):
        y = [100 * r["rate"] for r in rows]
        err = [[max(0.0, 100 * (r["rate"] - r["wilson"][0])) for r in rows],  # 0 where rounding crosses the rate
               [max(0.0, 100 * (r["wilson"][1] - r["rate"])) for r in rows]]
        ax.errorbar([r["offset_cm"] for r in rows], y, yerr=err, capsize=3, **style)

    fig, ax = plt.subplots(figsize=(5, 3.4))
    fixed = [r for r in done if not r.get("in_loop")]
    if fixed:
        errorbar(fixed, marker="o", color="tab:blue", label="fixed offset")
    for row in (r for r in done if r.get("in_loop")):  # drawn at the median of the errors it drew from
        errorbar([row], marker="s", color="tab:orange", linestyle="none",
                 label="the world model's in-loop errors (at their median)")
        ax.axvline(row["offset_cm"], color="tab:orange", alpha=0.4, linestyle="--")
        ax.legend(fontsize=7, loc="upper right")
    ax.set_xlabel("goal offset of the exact plans (cm)")
    ax.set_ylabel("success (%)")
    ax.set_title(f"{task}, {policy} trained on exact plans, {done[0]['episodes']} paired seeds", fontsize=9)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out


def _stored_records(config: ReproduceConfig, work: Path, results: Path):
    """(task, stage, record, current) for every stage with a record file; ``current``: made with the stage's
    settings of now. Each file is read once."""
    for task in config.tasks:
        for stage in plan_stages(config, task, work):
            path = record_path(results, stage)
            if path.is_file():
                record = json.loads(path.read_text())
                yield task, stage, record, same_settings(record.get("settings"), stage.settings(work))


def stale_records(config: ReproduceConfig, work: Path, results: Path) -> list[str]:
    """One line per stage whose record exists but no longer matches its settings (an evaluation's line has
    the success it recorded)."""
    lines = []
    for task, stage, record, current in _stored_records(config, work, results):
        if current:
            continue
        line = f"{task} {stage.name}, recorded {record.get('date', '?')}"
        if stage.name.startswith("eval-"):
            wins = _successes(record)
            line += f": {sum(wins.values())}/{len(wins)} successes"
        lines.append(line)
    return lines


def record_notes(config: ReproduceConfig, work: Path, results: Path) -> list[str]:
    """One line per current record that carries a ``note``: what its numbers need to be read right (a stage
    resumed from an identical finished run, a wall time inflated by other jobs). Notes are written by hand
    into the record; the driver never writes one."""
    return [f"{task} {stage.name}: {record['note']}"
            for task, stage, record, current in _stored_records(config, work, results)
            if current and record.get("note")]


def earlier_inputs(config: ReproduceConfig, work: Path, results: Path) -> list[str]:
    """Current records made from other inputs than those their inputs' records describe. A stage re-made
    (a training on another machine differs from the first in floating point; a flow file re-made by changed
    code) replaces its record, while the later stages' records made before keep theirs. An evaluation names
    the weights it ran (``meta.weights_sha256``): one line per policy or world model that the evaluations
    ran as more than one set of weights. A record that names none is older than an input's record when
    that one was made on a later day."""
    current = [(task, stage, record) for task, stage, record, ok in _stored_records(config, work, results) if ok]
    dates = {(task, stage.name): record.get("date", "") for task, stage, record in current}
    ran: dict[tuple[str, str, str], dict[str, list[str]]] = {}
    older: list[str] = []
    for task, stage, record in current:
        command = stage.commands[-1]
        digests = record.get("result", {}).get("meta", {}).get("weights_sha256") or {}
        for role in digests if command[0] == "eval" else ():
            path = Path(option_value(command, f"--{role}") or "")
            folder = path.parent.name if path.name == "model" else path.name
            ran.setdefault((task, role, folder), {}).setdefault(digests[role], []).append(stage.name)
        for need in () if digests else stage.needs:
            made = dates.get((task, need.name))
            if made is not None and made > record.get("date", ""):
                older.append(f"{task} {stage.name} (recorded {record.get('date')}) was made from an earlier "
                             f"{need.name} than its record (made {made})")
    return [f"{task} {role} {folder}: " + "; ".join(f"weights {digest} ran {', '.join(stages)}"
                                                     for digest, stages in by_digest.items())
            for (task, role, folder), by_digest in ran.items() if len(by_digest) > 1] + older


def reported_tasks(config: ReproduceConfig, results: Path) -> tuple[str, ...]:
    """The run's tasks and every other one with records, so that a run restricted to one task (``--tasks``)
    rewrites the report without dropping the others' rows; the default order first."""
    results = Path(results)
    recorded = {p.name for p in results.iterdir() if p.is_dir()} if results.is_dir() else set()
    tasks = [t for t in ReproduceConfig().tasks if t in recorded or t in config.tasks]
    return tuple(tasks + [t for t in config.tasks if t not in tasks])


def _plan_error_section(rows: list[dict]) -> list[str]:
    """The plan arms' in-loop plan errors (``eval --plan-error``) per atomic task: over all plans, and over
    those whose oracle reference holds (loop/plan_error.py)."""
    measured = [r for r in rows if r.get("plan_error")]
    if not measured:
        return []
    lines = ["", "## Plan error in the loop", "",
             "Each plan of the world model against the oracle's plan from the same state and points: the goal "
             "error (the distance between the two plans' centroids at the goal keyframe) and the horizon L2, "
             "medians, per atomic task of the expert (0: the first). The oracle matches the robot's state only; "
             "where the robot does not hold what the expert holds (a grasp that failed: the gripper closed, the "
             "cube still on the table) its plan is no reference, so the errors are also given over the plans "
             "whose task grasp flags agree with the expert's.", "",
             "| task | policy | atomic task | plans | goal error | reference holds: plans | goal error | "
             "horizon L2 |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]

    def cm(stats: dict | None, key: str) -> str:
        return "-" if not stats else f"{stats[key]['median'] * 100:.1f} cm"

    for r in measured:
        summary, matched = r["plan_error"], r["plan_error"].get("matched", {})
        for task in (k for k in summary if k not in ("all", "matched")):
            held = matched.get(task)
            lines.append(f"| {r['task']} | {r['policy']} | {task} | {summary[task]['plans']} | "
                         f"{cm(summary[task], 'goal_error')} | {held['plans'] if held else '-'} | "
                         f"{cm(held, 'goal_error')} | {cm(held, 'horizon_l2')} |")
    return lines


def write_report(config: ReproduceConfig, work: Path, results: Path) -> Path:
    from roboflow4d.fileio import atomic_path

    config = dataclasses.replace(config, tasks=reported_tasks(config, results))
    if any(ledger_path(results, task).is_file() for task in config.tasks):
        config = dataclasses.replace(config, sealed=True)  # a run without --sealed keeps the sealed table
    rows = report_rows(config, work, results)
    lines = [
        "# ManiSkill3: base policies against policies with RoboFlow4D plans",
        "",
        f"Written by `roboflow4d reproduce --report` from the stage records in `{results.name}/` (commands, settings,",
        "machine, date and wall time of every stage are in those records). Settings:",
        f"policies on {config.demos} motion-planned demos per task, {config.policy_steps} steps x 64; each task's "
        "world model its named recipe (docs/recipes.md, below); training seed "
        f"{config.seed};",
        f"{config.episodes} closed-loop episodes per arm on seeds {config.eval_seed}.."
        f"{config.eval_seed + config.episodes - 1} (the same for every arm), step budgets "
        + ", ".join(f"{t} {STEP_BUDGETS.get(t, 100)}" for t in config.tasks) + ";",
        "sync loop; " + (f"the plan arms get a new plan every {config.plan_every} action chunk(s) (below)"
                         if config.plan_every else "a new plan per atomic task")
        + "; " + ("the model arm runs the oracle arm's policy (trained on exact flows) on the world model's "
                  "plans, snapped onto its goal reading where it reads one (PickCube-v1/diagnostics.md)"
                  if config.plan_policy == "oracle" else
                  "the model arm's policy is trained on the frozen world model's plans (the paper's protocol)")
        + ". Paper: the published success rates (their budgets and models; the paper trains the model arm's "
          "policy on the frozen world model's plans).",
        "",
        "| task | policy | flow | success | 95% Wilson | vs base, same seeds (McNemar p) | paper | held-out MSE |"
        " planner / policy ms | train + eval h |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        paper = "-" if r["paper"] is None else f"{r['paper']}%"
        if "successes" not in r:
            lines.append(f"| {r['task']} | {r['policy']} | {r['flow']} | not yet run | | | {paper} | | | |")
            continue
        lo, hi = r["wilson"]
        paired = _paired_cell(r)
        mse = f"{r['val_mse']:.4f}" if "val_mse" in r else "-"
        ms = "-" if r["planner_ms"] is None else f"{r['planner_ms'] * 1e3:.0f}"
        hours = r.get("train_hours", 0.0) + r["hours"]
        lines.append(f"| {r['task']} | {r['policy']} | {r['flow']} | {r['successes']}/{r['episodes']} = "
                     f"{r['rate']:.0%} | {lo:.0%}-{hi:.0%} | {paired} | {paper} | {mse} | "
                     f"{ms} / {r['policy_ms'] * 1e3:.0f} | {hours:.2f} |")
    sealed = sealed_rows(config, work, results)
    if sealed:
        last = config.sealed_seed + config.sealed_episodes - 1
        lines += ["", f"## The sealed table: seeds {config.sealed_seed}..{last}",
                  "", "Measured once, after every choice: each arm on the sealed seeds, paired across arms; the "
                  "headline policy's base and plan arms with each training seed (successes per seed, then the "
                  "mean and sd of the rates); the comparison pools the pairs of every training seed. Earlier: "
                  "runs of the same stages before the one counted (`TASK/sealed_ledger.json` lists them all).",
                  "", "| task | policy | flow | successes per training seed | mean ± sd | vs base, pooled pairs "
                  "(McNemar p) | earlier runs |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in sealed:
            per_seed = ", ".join(f"seed {s}: {sum(w.values())}/{len(w)}" for s, w in sorted(r["seeds"].items()))
            mean = "-" if "mean" not in r else (f"{r['mean']:.0%}" + ("" if r["sd"] is None else
                                                                     f" ± {100 * r['sd']:.0f}"))
            lines.append(f"| {r['task']} | {r['policy']} | {r['flow']} | {per_seed or 'not yet run'} | {mean} | "
                         f"{_paired_cell(r)} | {r['earlier']} |")
    lines += ["", "## The world models", "",
              "Horizon error at the goal keyframe (static baseline in brackets) on the held-out split of the "
              "recipe's own demos, and on the task's sealed test file (30 demos from seed 30000, which no choice "
              "saw).", "", "| task | recipe | demos | held-out | sealed test |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['task']} | {r['recipe']} | {r['demos']} | {_world_cell(r.get('val'))} | "
              f"{_world_cell(r.get('test'))} |" for r in world_rows(config, work, results)]
    ablation = ratio_rows(config, work, results)
    if ablation:
        lines += ["", f"## The fast/slow ratio r ({config.ablation_task}, dp with RoboFlow4D plans)", "",
                  "r: whole action chunks the executor runs per plan (8 control steps each); \"atomic\": a new "
                  "plan when the atomic task completes (the paper's rule). Each is paired against the rule of the "
                  "table above. Counted in control steps instead, r < 8 cuts every chunk short: see "
                  "PushCube-v1/diagnostics.md.",
                  "", "| r | success | 95% Wilson | plans per episode | vs the table's rule, same seeds (McNemar p) |",
                  "| --- | --- | --- | --- | --- |"]
        for r in ablation:
            if "successes" not in r:
                lines.append(f"| {r['r']} | not yet run | | | |")
                continue
            lo, hi = r["wilson"]
            lines.append(f"| {r['r']} | {r['successes']}/{r['episodes']} = {r['rate']:.0%} | {lo:.0%}-{hi:.0%} | "
                         f"{r['plans']:.1f} | {_paired_cell(r)} |")
    ladder = ladder_rows(config, work, results)
    if any("successes" in r for r in ladder):
        task, policy = config.ladder_task, config.ladder_policy
        image = plot_ladder(ladder, task, policy, results.parent.parent / "images" / f"ladder_{task}.png")
        lines += ["", f"## The plan-error ladder ({task}, {policy} trained on exact plans)", "",
                  "The oracle arm's policy acting on the oracle's exact plans with their goal moved by a random 3D "
                  "offset of fixed length (direction uniform on the sphere, a new one per plan; keyframe k of K "
                  "moved by k/(K-1) of it, `eval --plan-offset`): how accurate a planner must be for its plans to "
                  "pay. Each rung is paired against the exact plans (0 cm) on the same seeds.",
                  "", "| goal offset | success | 95% Wilson | plans per episode | vs 0 cm, same seeds (McNemar p) |",
                  "| --- | --- | --- | --- | --- |"]
        for r in ladder:
            if "successes" not in r:
                lines.append(f"| {_ladder_label(r)} | not yet run | | | |")
                continue
            lo, hi = r["wilson"]
            lines.append(f"| {_ladder_label(r)} | {r['successes']}/{r['episodes']} = {r['rate']:.0%} | "
                         f"{lo:.0%}-{hi:.0%} | {r['plans']:.1f} | {_paired_cell(r)} |")
        if image is not None:
            lines += ["", f"![success against the goal offset](../images/{image.name})"]
        if (results / task / "diagnostics.md").is_file():
            lines += ["", f"What the ladder says of the world model's plans, with the arms that tell its causes "
                          f"apart: [{task}/diagnostics.md]({results.name}/{task}/diagnostics.md)."]
    progress = [r for r in rows if r.get("milestones")]
    if progress:
        lines += ["", "## How far the episodes got", "",
                  "Episodes in which each of the task's own progress flags held at some step (success needs more: "
                  "PickCube the cube at the goal and the robot still, StackCube the cube on the other, released "
                  "and still).", ""]
        lines += [f"- {r['task']} {r['policy']} {r['flow']}: "
                  + ", ".join(f"{k} {v}/{r['episodes']}" for k, v in r["milestones"].items()) for r in progress]
    lines += _plan_error_section(rows)
    notes = record_notes(config, work, results)
    if notes:
        lines += ["", "## Notes on the records", ""] + [f"- {line}" for line in notes]
    mixed = earlier_inputs(config, work, results)
    if mixed:
        lines += ["", "## Records made from earlier inputs", "",
                  "A stage made again replaces its record when the result differs (a training on another machine, "
                  "whose floating point differs, gives weights that differ in the last digits), while the records "
                  "of later stages made before keep theirs. Each evaluation's record names the weights it ran (the "
                  "first 16 hex digits of their SHA-256); for older records, the dates tell:", ""]
        lines += [f"- {line}" for line in mixed]
    stale = stale_records(config, work, results)
    if stale:
        lines += ["", "## Records from earlier settings", "",
                  "Kept, but not in the tables: each was made with another command line or world-model preset "
                  "than the current one, and the next run re-runs it.", ""]
        lines += [f"- {line}" for line in stale]
    out = results.parent / "maniskill.md"
    with atomic_path(out) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return out
