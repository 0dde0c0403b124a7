"""The reproduction driver: stage order, resuming from records, re-running what changed, and the report.

The stages' commands are replaced by a fake that writes what each real command would write, so these
tests check the driver's bookkeeping; the commands themselves have their own tests."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.reproduce import driver as rp
from roboflow4d.reproduce import report as rr
from roboflow4d.reproduce import stages

# the per-atomic-task loop rule: the ratio ablation then pairs r = 2 and r = 1 against it; the model arm's
# policy learns on the world model's plans (the paper's protocol; the default, exact flows, is tested alone)
CONFIG = stages.ReproduceConfig(tasks=("PushCube-v1",), policies=("dp",), flows=("none", "model"), episodes=4,
                                ratios=(2, 1), plan_every=None, plan_policy="model")


def _arg(command: list[str], name: str) -> Path:
    return Path(command[command.index(name) + 1])


class FakeCommands:
    """Stands in for ``run_child``: records each command and writes its outputs."""

    def __init__(self, fail: str | None = None):
        self.calls: list[str] = []
        self.fail = fail

    def __call__(self, argv, **kwargs):
        command = argv[3:]  # after python -m roboflow4d.cli
        name = command[0]
        self.calls.append(name)
        if name == self.fail:
            return 1
        if name == "collect":
            out = _arg(command, "--out")
            out.mkdir(parents=True, exist_ok=True)
            (out / "collect.json").write_text(json.dumps({"env_id": "PushCube-v1", "kept": [0, 1], "failed_plan": [],
                                                          "failed_replay": [], "config": {"big": 1}}))
        elif name == "make-flows":
            with h5py.File(_arg(command, "--out"), "w") as f:
                f["split"] = np.array([2, 2, 2] if "--test" in command else [0, 0, 1], np.uint8)
                f["episode_names"] = np.array([b"a", b"b"])
        elif name == "goal-views":
            with h5py.File(_arg(command, "--out"), "w") as f:
                f.create_group("episodes/0")
        elif name == "train-flow":
            (_arg(command, "--out") / "model").mkdir(parents=True, exist_ok=True)
            (_arg(command, "--out") / "model" / "model.safetensors").write_bytes(b"x")
        elif name == "eval-flow":
            _arg(command, "--out").write_text(json.dumps({"horizon_l2": 0.02, "static": {"horizon_l2": 0.1},
                                                          "samples": 3, "model": str(_arg(command, "--model"))}))
        elif name == "train-policy":
            (_arg(command, "--out") / "model").mkdir(parents=True, exist_ok=True)
            (_arg(command, "--out") / "model" / "policy.safetensors").write_bytes(b"x")
        elif name == "eval-policy":
            (_arg(command, "--run") / "eval_val.json").write_text(json.dumps({"mse": 0.01}))
        elif name == "eval":
            with_planner = "--planner" in command
            wins = [True, True, True, False] if with_planner else [True, False, False, False]
            if "--replan-every" in command:  # the r ablation: r = 1 solves everything, r = 2 nothing
                wins = [_arg(command, "--replan-every") == Path("1")] * 4
            if "--plan-offset" in command and float(command[command.index("--plan-offset") + 1]) > 0:
                wins = [False] * 4  # the ladder: plans sent 4 cm off fail
            meta = {}
            if "--plan-offset-from" in command:  # the rung of the world model's in-loop errors
                wins, meta = [True, True, False, False], {"plan_offset": {"median": 0.03, "lengths": 12}}
            episodes = [{"seed": 1000 + i, "success": w, "tcp_path": [[0.0, 0.0, 0.0]] * 50}
                        for i, w in enumerate(wins)]
            summary = {"planner_latency_s": {"median": 0.01 if with_planner else None},
                       "policy_latency_s": {"median": 0.02}, "planner_calls_per_episode": 3.0,
                       "milestones": {"is_grasped": 4 if with_planner else 2}}
            if "--plan-error" in command:
                def stats(plans, goal):
                    return {"plans": plans, "goal_error": {"median": goal, "mean": goal},
                            "horizon_l2": {"median": goal + 0.01, "mean": goal + 0.01}}
                summary["plan_error"] = {"all": stats(9, 0.05), "0": stats(5, 0.02), "1": stats(4, 0.12),
                                         "matched": {"all": stats(7, 0.03), "0": stats(5, 0.02),
                                                     "1": stats(2, 0.045)}}
            out = _arg(command, "--out")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps({"meta": meta, "episodes": episodes, "summary": summary}))
        return 0


@pytest.fixture(autouse=True)
def plain_world(request, monkeypatch):
    """The driver's bookkeeping is tested on the plain world stage (cpu-tiny on the policies' flows); the
    tests marked ``recipes`` get each task's named recipe, as the real driver does."""
    if "recipes" not in request.keywords:
        monkeypatch.setattr(stages, "recipe_of_task", lambda task: None)


@pytest.fixture
def fake(monkeypatch):
    commands = FakeCommands()
    monkeypatch.setattr(rp, "run_child", commands)
    return commands


def _run(tmp_path: Path, config=CONFIG, **kwargs) -> Path:
    return rp.reproduce(config, tmp_path / "work", tmp_path / "results" / "maniskill", log=lambda _: None, **kwargs)


def test_dry_run_lists_every_stage_once_dependencies_first(tmp_path, fake):
    lines = []
    rp.reproduce(CONFIG, tmp_path / "work", tmp_path / "results", dry_run=True, log=lines.append)
    stages = [line.split("]")[1].split(":")[0].strip() for line in lines]
    assert stages == ["collect", "flows", "world", "policy-dp-none", "eval-dp-none", "policy-dp-model",
                      "eval-dp-model", "eval-dp-model-r2", "eval-dp-model-r1"]
    assert fake.calls == []


def test_records_make_a_second_run_and_a_fresh_machine_run_nothing(tmp_path, fake):
    _run(tmp_path)
    assert fake.calls == ["collect", "make-flows", "train-flow", "eval-flow", "train-policy", "eval-policy", "eval",
                          "train-policy", "eval-policy", "eval", "eval", "eval"]
    record = json.loads((tmp_path / "results/maniskill/PushCube-v1/eval-dp-model.json").read_text())
    assert "tcp_path" not in record["result"]["episodes"][0] and record["settings"]["commands"][0][0] == "eval"
    assert "WORK" in " ".join(record["settings"]["commands"][0])  # no machine path in a committed record
    flows = json.loads((tmp_path / "results/maniskill/PushCube-v1/flows.json").read_text())
    assert flows["result"] == {"samples": 3, "episodes": 2, "split": {"train": 2, "val": 1}}
    world = json.loads((tmp_path / "results/maniskill/PushCube-v1/world.json").read_text())
    assert world["result"]["model"] == "WORK/PushCube-v1/world/model"  # results hold no machine path either
    collect = json.loads((tmp_path / "results/maniskill/PushCube-v1/collect.json").read_text())
    assert collect["result"] == {"env_id": "PushCube-v1", "kept": [0, 1], "failed_plan": [], "failed_replay": []}
    fake.calls.clear()
    _run(tmp_path)
    shutil.rmtree(tmp_path / "work")  # another machine: the records alone
    _run(tmp_path)
    assert fake.calls == []


def test_a_stage_rebuilt_to_the_same_result_keeps_its_record_and_lists_the_rebuild(tmp_path, fake):
    _run(tmp_path)
    results = tmp_path / "results/maniskill/PushCube-v1"
    first = {name: json.loads((results / f"{name}.json").read_text()) for name in ("collect", "flows", "world")}
    for name in first:  # as an earlier machine left them
        (results / f"{name}.json").write_text(json.dumps({**first[name], "date": "2026-01-01", "seconds": 9.0}))
    shutil.rmtree(tmp_path / "work")
    (results / "policy-dp-model.json").unlink()
    fake.calls.clear()
    _run(tmp_path, only=["policy-dp-model"])
    assert fake.calls[:4] == ["collect", "make-flows", "train-flow", "eval-flow"]
    for name in first:
        record = json.loads((results / f"{name}.json").read_text())
        assert (record["date"], record["seconds"]) == ("2026-01-01", 9.0)
        assert len(record["rebuilt"]) == 1 and record["rebuilt"][0]["seconds"] < 60
    record = json.loads((results / "policy-dp-model.json").read_text())
    assert "rebuilt" not in record and record["date"] != "2026-01-01"


def test_changed_settings_rerun_the_stage_and_rebuild_missing_inputs(tmp_path, fake):
    _run(tmp_path)
    shutil.rmtree(tmp_path / "work")
    fake.calls.clear()
    _run(tmp_path, stages.ReproduceConfig(**{**CONFIG.__dict__, "episodes": 6}))
    # the evaluations changed; their policies and world model are rebuilt first (their records still hold)
    assert fake.calls.count("eval") == 4 and fake.calls.count("train-policy") == 2
    assert fake.calls.count("train-flow") == 1 and fake.calls.count("collect") == 1


def test_a_failing_stage_stops_with_the_command_and_keeps_finished_stages(tmp_path, monkeypatch):
    monkeypatch.setattr(rp, "run_child", FakeCommands(fail="train-flow"))
    with pytest.raises(RoboFlow4DError, match="stage PushCube-v1/world failed .*roboflow4d train-flow"):
        _run(tmp_path)
    assert (tmp_path / "results/maniskill/PushCube-v1/flows.json").exists()
    assert not (tmp_path / "results/maniskill/PushCube-v1/world.json").exists()


def test_report_pairs_each_flow_arm_with_its_base_on_the_same_seeds(tmp_path, fake):
    report = _run(tmp_path).read_text()
    row = next(line for line in report.splitlines() if "| dp | model |" in line)
    assert "3/4 = 75%" in row and "+2 / -0 (p = 0.50)" in row and "| 41% |" in row
    base = next(line for line in report.splitlines() if "| dp | none |" in line)
    assert "1/4 = 25%" in base and "| 31% |" in base
    progress = report.split("## How far the episodes got")[1]
    assert "- PushCube-v1 dp none: is_grasped 2/4" in progress and "- PushCube-v1 dp model: is_grasped 4/4" in progress
    plan_error = report.split("## Plan error in the loop")[1].splitlines()
    carry = next(line for line in plan_error if line.startswith("| PushCube-v1 | dp | 1 |"))
    assert carry == "| PushCube-v1 | dp | 1 | 4 | 12.0 cm | 2 | 4.5 cm | 5.5 cm |"


def test_the_report_names_records_made_from_earlier_inputs(tmp_path, fake):
    """A training re-made on another machine replaces its record; evaluations made before keep theirs, and
    the report says which arms ran which weights (or, for records too old to name them, which ran a training
    older than the record)."""
    report = _run(tmp_path).read_text()
    assert "## Records made from earlier inputs" not in report
    records = tmp_path / "results" / "maniskill" / "PushCube-v1"
    for name, digest in (("eval-dp-model", "aaaa"), ("eval-dp-model-r2", "bbbb"), ("eval-dp-model-r1", "bbbb")):
        record = json.loads((records / f"{name}.json").read_text())
        record["result"]["meta"]["weights_sha256"] = {"policy": digest}
        (records / f"{name}.json").write_text(json.dumps(record))
    base = json.loads((records / "eval-dp-none.json").read_text())
    (records / "eval-dp-none.json").write_text(json.dumps({**base, "date": "2000-01-01"}))
    report = rr.write_report(CONFIG, tmp_path / "work", tmp_path / "results" / "maniskill").read_text()
    lines = report.split("## Records made from earlier inputs")[1].split("\n## ")[0]
    assert "- PushCube-v1 policy dp-model: weights aaaa ran eval-dp-model; weights bbbb ran eval-dp-model-r2, " \
           "eval-dp-model-r1" in lines
    assert "- PushCube-v1 eval-dp-none (recorded 2000-01-01) was made from an earlier policy-dp-none than its " \
           "record" in lines


def test_a_stage_named_to_rerun_runs_once_more_whatever_its_record(tmp_path, fake):
    _run(tmp_path)
    fake.calls.clear()
    record = tmp_path / "results" / "maniskill" / "PushCube-v1" / "eval-dp-none.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), "date": "2000-01-01"}))
    _run(tmp_path, only=["eval-dp-none"], rerun=["PushCube-v1/eval-dp-none"])
    assert fake.calls == ["eval"]  # its inputs are recorded and present: only the stage itself
    again = json.loads(record.read_text())  # the same result here: the record keeps its run and lists this one
    assert again["date"] == "2000-01-01" and len(again["rebuilt"]) == 1
    fake.calls.clear()
    _run(tmp_path, only=["eval-dp-none"])
    assert fake.calls == []


def test_another_thread_or_worker_count_reruns_nothing(tmp_path, fake):
    _run(tmp_path)
    fake.calls.clear()
    _run(tmp_path, stages.ReproduceConfig(**{**CONFIG.__dict__, "threads": 16, "workers": 8}))
    assert fake.calls == []


def test_ratio_ablation_is_paired_against_the_atomic_rule(tmp_path, fake):
    report = _run(tmp_path).read_text()
    table = report.split("## The fast/slow ratio r")[1].splitlines()
    atomic = next(line for line in table if line.startswith("| atomic (the table's rule) |"))
    r1 = next(line for line in table if line.startswith("| 1 |"))
    r2 = next(line for line in table if line.startswith("| 2 |"))
    assert "3/4 = 75%" in atomic
    assert "4/4 = 100%" in r1 and "+1 / -0 (p = 1.00)" in r1
    assert "0/4 = 0%" in r2 and "+0 / -3 (p = 0.25)" in r2


def test_the_plan_error_ladder_pairs_each_rung_with_the_exact_plans_and_plots_it(tmp_path, fake):
    import dataclasses

    config = dataclasses.replace(CONFIG, flows=("none", "oracle"), ladder_task="PushCube-v1", ladder_policy="dp",
                                 ladder_offsets=(0.0, 0.04), ladder_episodes=6)
    planned = {s.name: s for s in stages.plan_stages(config, "PushCube-v1", tmp_path / "work")}
    assert list(planned)[-2:] == ["ladder-dp-0cm", "ladder-dp-4cm"]
    rung, exact = planned["ladder-dp-4cm"].commands[0], planned["eval-dp-oracle"].commands[0]
    assert rung[-2:] == ["--plan-offset", "0.04"] and "oracle" in rung
    # the rungs run on more seeds than the table's arms, from the same first seed
    assert rung[rung.index("--episodes") + 1] == "6" and exact[exact.index("--episodes") + 1] == "4"
    assert rung[rung.index("--seed") + 1] == exact[exact.index("--seed") + 1]
    report = _run(tmp_path, config).read_text()
    table = report.split("## The plan-error ladder (PushCube-v1, dp trained on exact plans)")[1].splitlines()
    assert next(line for line in table if line.startswith("| 0 cm |")).startswith("| 0 cm | 3/4 = 75% |")
    assert "0/4 = 0%" in (far := next(line for line in table if line.startswith("| 4 cm |")))
    assert "+0 / -3 (p = 0.25)" in far
    assert (tmp_path / "images/ladder_PushCube-v1.png").stat().st_size > 1000  # docs/images beside docs/results
    assert "![success against the goal offset](../images/ladder_PushCube-v1.png)" in report


def test_a_changed_world_model_preset_reruns_the_model_arm_and_not_the_base(tmp_path, fake, monkeypatch):
    _run(tmp_path)
    fake.calls.clear()
    from roboflow4d.model import config as model_config

    changed = {**model_config.PRESETS, "cpu-tiny": model_config.PRESETS["cpu-tiny"].replace(depth=5)}
    monkeypatch.setattr(model_config, "PRESETS", changed)
    report = rr.write_report(CONFIG, tmp_path / "work", tmp_path / "results" / "maniskill").read_text()
    row = next(line for line in report.splitlines() if "| dp | model |" in line)
    assert "not yet run" in row and "| dp | none | 1/4 = 25%" in report  # the base arm's record still holds
    stale = report.split("## Records from earlier settings")[1]
    assert "- PushCube-v1 world, recorded" in stale and "PushCube-v1 eval-dp-model, recorded" in stale
    assert "3/4 successes" in stale and "eval-dp-none" not in stale
    _run(tmp_path)
    # the world model and the policy trained on its plans, and their evaluation; the base arm's records hold
    assert fake.calls.count("train-flow") == 1 and fake.calls.count("train-policy") == 1
    assert fake.calls.count("eval") == 1 + len(CONFIG.ratios) and fake.calls.count("collect") == 0  # + r ablation


def test_an_option_added_to_the_model_config_later_reruns_nothing(tmp_path, fake):
    _run(tmp_path)
    fake.calls.clear()
    # records as written before the preset had `point_crop` (an option added off by default)
    rewritten = 0
    for path in (tmp_path / "results").rglob("*.json"):
        text = path.read_text()
        if '"point_crop"' in text:
            path.write_text(text.replace('"point_crop": 0,', ""))
            assert '"point_crop"' not in path.read_text()
            rewritten += 1
    assert rewritten >= 4  # the world stage's record and those of the stages that need it
    report = rr.write_report(CONFIG, tmp_path / "work", tmp_path / "results" / "maniskill").read_text()
    assert "## Records from earlier settings" not in report and "not yet run" not in report
    # one stage interrupted, its marker written before the option existed: it resumes into its output
    record = tmp_path / "results/maniskill/PushCube-v1/eval-dp-model.json"
    stage = next(s for s in stages.plan_stages(CONFIG, "PushCube-v1", (tmp_path / "work").resolve())
                 if s.name == "eval-dp-model")
    stages._marker(stage.output).write_text(json.dumps(json.loads(record.read_text())["settings"]))
    record.unlink()
    _run(tmp_path)
    assert fake.calls == ["eval"]
    assert not [p for p in (tmp_path / "work").rglob("*") if ".earlier-" in p.name]  # nothing moved aside


def test_a_record_made_before_the_driver_wrote_out_the_query_frame_reruns_nothing(tmp_path, fake):
    flows_stage = next(s for s in stages.plan_stages(CONFIG, "PushCube-v1", tmp_path) if s.name == "flows")
    assert flows_stage.commands[0][-2:] == ["--query-frame", "first"]  # not make-flows' default ("start")
    _run(tmp_path)
    records = list((tmp_path / "results").rglob("*.json"))
    spelled = '"make-flows", "--demos", "WORK/PushCube-v1/demos", "--out", "WORK/PushCube-v1/flows.h5", ' \
              '"--query-frame", "first"'
    old = '"make-flows", "--demos", "WORK/PushCube-v1/demos", "--out", "WORK/PushCube-v1/flows.h5"'
    for path in records:  # as written when make-flows' default was the first frame and the driver left it out
        path.write_text(json.dumps(json.loads(path.read_text())).replace(spelled, old))
    assert sum(old + "]" in path.read_text() for path in records) == len(records) - 1  # all but collect
    fake.calls.clear()
    _run(tmp_path)
    assert fake.calls == []
    flows = tmp_path / "results/maniskill/PushCube-v1/flows.json"
    flows.write_text(flows.read_text().replace(old + "]", old + ', "--query-frame", "start"]'))
    fake.calls.clear()
    _run(tmp_path, only=["flows"])
    assert fake.calls == ["make-flows"]  # another value is another command


def test_a_rerun_moves_outputs_of_other_settings_aside_and_keeps_an_interrupted_run(tmp_path, fake, monkeypatch):
    _run(tmp_path)
    work = (tmp_path / "work").resolve()
    world = work / "PushCube-v1" / "world"
    (world / "old-run.txt").write_text("made with the earlier preset")
    from roboflow4d.model import config as model_config

    changed = {**model_config.PRESETS, "cpu-tiny": model_config.PRESETS["cpu-tiny"].replace(depth=5)}
    monkeypatch.setattr(model_config, "PRESETS", changed)
    _run(tmp_path)
    moved = sorted(world.parent.glob("world.earlier-*"))
    assert len(moved) == 1 and (moved[0] / "old-run.txt").read_text() == "made with the earlier preset"
    assert not (world / "old-run.txt").exists() and (world / "model" / "model.safetensors").exists()
    assert sorted(p.name for p in (work / "PushCube-v1" / "policy").glob("dp-model.earlier-*"))  # its policy too
    assert not list((work / "PushCube-v1" / "policy").glob("dp-none.earlier-*"))  # the base arm is untouched

    # an interrupted run with the current settings: its partial outputs stay, so the command can resume
    stage = next(s for s in stages.plan_stages(CONFIG, "PushCube-v1", work) if s.name == "world")
    (tmp_path / "results" / "maniskill" / "PushCube-v1" / "world.json").unlink()
    (world / "training_state.partial").write_text("step 1500")
    stages._marker(stage.output).write_text(json.dumps(stage.settings(work)))  # as the interrupted run left it
    _run(tmp_path)
    assert (world / "training_state.partial").read_text() == "step 1500"
    assert not stages._marker(stage.output).exists()  # finished now
    assert len(list(world.parent.glob("world.earlier-*"))) == 1


def test_a_recorded_stage_left_half_made_on_a_fresh_machine_runs_again_before_use(tmp_path, fake, monkeypatch):
    _run(tmp_path)
    shutil.rmtree(tmp_path / "work")  # a fresh machine: the records only
    (tmp_path / "results/maniskill/PushCube-v1/policy-dp-none.json").unlink()  # a stage that needs the demos

    def killed_collect(argv, **kwargs):  # writes its progress file, then dies, as a stopped collect does
        fake(argv, **kwargs)
        return 1 if argv[3] == "collect" else 0

    monkeypatch.setattr(rp, "run_child", killed_collect)
    with pytest.raises(RoboFlow4DError, match="collect failed"):
        _run(tmp_path, only=["policy-dp-none"])
    assert (tmp_path / "work" / "PushCube-v1" / "demos" / "collect.json").exists()
    monkeypatch.setattr(rp, "run_child", fake)
    fake.calls.clear()
    _run(tmp_path, only=["policy-dp-none"])
    assert fake.calls == ["collect", "make-flows", "train-policy", "eval-policy"]  # not flows of half the demos
    assert not list((tmp_path / "work").rglob("*.stage.json"))


def test_a_note_in_a_current_record_reaches_the_report(tmp_path, fake):
    _run(tmp_path)
    record_path = tmp_path / "results" / "maniskill" / "PushCube-v1" / "policy-dp-model.json"
    record = json.loads(record_path.read_text())
    record["note"] = "shared the cores with two other trainings"
    record_path.write_text(json.dumps(record))
    report = rr.write_report(CONFIG, tmp_path / "work", tmp_path / "results" / "maniskill").read_text()
    notes = report.split("## Notes on the records")[1]
    assert "- PushCube-v1 policy-dp-model: shared the cores with two other trainings" in notes
    assert "eval-dp-none" not in notes  # records without a note add no line


def test_a_run_of_one_task_keeps_the_other_tasks_in_the_report(tmp_path, fake):
    _run(tmp_path)
    report = _run(tmp_path, stages.ReproduceConfig(**{**CONFIG.__dict__, "tasks": ("PickCube-v1",)}),
                  only=["collect"]).read_text()
    push = [line for line in report.splitlines() if line.startswith("| PushCube-v1 | dp | model |")]
    pick = [line for line in report.splitlines() if line.startswith("| PickCube-v1 | dp | model |")]
    assert len(push) == 1 and "3/4 = 75%" in push[0]
    assert len(pick) == 1 and "not yet run" in pick[0]
    assert report.index("| PushCube-v1 |") < report.index("| PickCube-v1 |")


def test_two_drivers_side_by_side_run_a_shared_stage_once(tmp_path, monkeypatch):
    import threading

    class SlowFlows(FakeCommands):
        """make-flows blocks until released, so the second driver arrives while it runs."""

        def __init__(self):
            super().__init__()
            self.started, self.release = threading.Event(), threading.Event()

        def __call__(self, argv, **kwargs):
            if argv[3] == "make-flows":
                self.started.set()
                assert self.release.wait(30)
            return super().__call__(argv, **kwargs)

    commands = SlowFlows()
    monkeypatch.setattr(rp, "run_child", commands)
    logs: list[str] = []
    errors: list[BaseException] = []

    def driver(only):
        try:
            rp.reproduce(CONFIG, tmp_path / "work", tmp_path / "results", only=only, log=logs.append)
        except BaseException as err:  # surfaced below
            errors.append(err)

    first = threading.Thread(target=driver, args=(["flows"],))
    first.start()
    assert commands.started.wait(30)
    second = threading.Thread(target=driver, args=(["policy-dp-none"],))
    second.start()
    for _ in range(300):  # the second driver needs the flows and must wait for the first one's run
        if any("another driver is running this stage" in line for line in logs):
            break
        threading.Event().wait(0.05)
    assert any("[PushCube-v1] flows: another driver" in line for line in logs)
    commands.release.set()
    first.join(30)
    second.join(30)
    assert not errors
    assert commands.calls.count("make-flows") == 1 and commands.calls.count("collect") == 1
    assert commands.calls.count("train-policy") == 1
    assert (tmp_path / "results/PushCube-v1/policy-dp-none.json").exists()


def test_a_driver_stopped_by_sigterm_stops_the_stage_it_runs(tmp_path):
    pid_file = tmp_path / "child.pid"
    child = f"import os, pathlib, time; pathlib.Path({str(pid_file)!r}).write_text(str(os.getpid())); time.sleep(60)"
    driver = ("import sys; from roboflow4d.reproduce import driver as rp\n"
              f"with rp.sigterm_exits():\n    rp.run_child([sys.executable, '-c', {child!r}], grace_s=5)")
    process = subprocess.Popen([sys.executable, "-c", driver])
    deadline = time.time() + 30
    while not pid_file.exists() and time.time() < deadline:
        time.sleep(0.05)
    child_pid = int(pid_file.read_text())
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=30) == 128 + signal.SIGTERM
    with pytest.raises(ProcessLookupError):  # the stage's process is gone with its driver
        os.kill(child_pid, 0)


@pytest.mark.recipes
def test_each_task_trains_its_recipe_and_measures_it_on_the_sealed_test_file(tmp_path, fake):
    config = stages.ReproduceConfig(tasks=("PickCube-v1",), policies=("dit",), flows=("none", "model", "oracle"),
                                    episodes=4, ladder_offsets=(0.0,), plan_policy="model")
    lines = []
    rp.reproduce(config, tmp_path / "work", tmp_path / "results", dry_run=True, log=lines.append)
    commands = {line.split("]")[1].split(":")[0].strip(): line for line in lines if line.startswith("[")}
    world = [name for name in commands if name not in ("collect", "flows")][:8]
    assert world == ["world-demos", "world-flows", "world-views-first", "world-views-carry", "world", "test-demos",
                     "test-flows", "world-test"]
    assert "--num-demos 300 --seed 0" in commands["world-demos"]  # the recipe's demos, not the policies' 100
    assert "--preset pick-goal --steps 3200" in commands["world"] and "--start-views" in commands["world"]
    assert "--num-demos 30 --seed 30000" in commands["test-demos"] and "--first-frame --test" in commands["test-flows"]
    # the model arm learns plans on the policies' demos with the model's history; the oracle arm keeps its file
    assert "plan-flows.h5 --policy dit --flow model:" in commands["policy-dit-model"]
    assert "flows.h5 --policy dit --flow oracle" in commands["policy-dit-oracle"]
    report = rp.reproduce(config, tmp_path / "work", tmp_path / "results" / "maniskill", log=lambda _: None)
    row = next(line for line in report.read_text().splitlines() if line.startswith("| PickCube-v1 | pick-goal |"))
    assert row == ("| PickCube-v1 | pick-goal | 300 | 2.00 cm (10.00 cm), 1/5.0, 3 samples | "
                   "2.00 cm (10.00 cm), 1/5.0, 3 samples |")
    recorded = json.loads((tmp_path / "results/maniskill/PickCube-v1/world.json").read_text())
    assert recorded["settings"]["defaults"]["recipe"] == "pick-goal"


def test_the_ladder_has_a_rung_of_the_world_models_own_in_loop_errors(tmp_path, fake):
    import dataclasses

    config = dataclasses.replace(CONFIG, flows=("none", "model", "oracle"), ladder_task="PushCube-v1",
                                 ladder_policy="dp", ladder_offsets=(0.0, 0.04), ratios=())
    planned = {s.name: s for s in stages.plan_stages(config, "PushCube-v1", tmp_path / "work")}
    assert "--plan-error" in planned["eval-dp-model"].commands[0]  # each model plan measured against the oracle
    rung = planned["ladder-dp-model"]
    assert rung.commands[0][-2:] == ["--plan-offset-from", str(planned["eval-dp-model"].output)]
    assert planned["eval-dp-model"] in rung.needs
    report = _run(tmp_path, config).read_text()
    table = report.split("## The plan-error ladder")[1].splitlines()
    row = next(line for line in table if line.startswith("| the world model's in-loop errors"))
    assert row.startswith("| the world model's in-loop errors, median 3.0 cm | 2/4 = 50% |")
    assert "+0 / -1 (p = 1.00)" in row  # paired against the exact plans (3/4)
    assert (tmp_path / "images/ladder_PushCube-v1.png").stat().st_size > 1000


def test_the_sealed_table_runs_every_arm_on_the_sealed_seeds_the_headline_with_each_seed_and_keeps_a_ledger(
        tmp_path, fake):
    import dataclasses

    config = dataclasses.replace(CONFIG, policies=("dp", "dit"), flows=("none", "model"), ratios=(), sealed=True,
                                 sealed_episodes=4, headline=(("PushCube-v1", "dit"),), training_seeds=(0, 1))
    planned = {s.name: s for s in stages.plan_stages(config, "PushCube-v1", tmp_path / "work")}
    sealed = [name for name in planned if name.startswith("sealed-")]
    assert sealed == ["sealed-dp-none", "sealed-dp-model", "sealed-dit-none", "sealed-dit-none-seed1",
                      "sealed-dit-model", "sealed-dit-model-seed1"]
    command = planned["sealed-dit-model-seed1"].commands[0]
    assert command[command.index("--seed") + 1] == "20000" and command[command.index("--episodes") + 1] == "4"
    assert command[command.index("--policy") + 1].endswith("policy/dit-model-seed1") and "--plan-error" in command
    train = planned["policy-dit-model-seed1"].commands[0]
    assert train[train.index("--seed") + 1] == "1" and train[train.index("--out") + 1].endswith("dit-model-seed1")
    assert not any(n.startswith("sealed-") for n in (s.name for s in stages.plan_stages(CONFIG, "PushCube-v1",
                                                                                           tmp_path / "work")))
    report = _run(tmp_path, config).read_text()
    table = report.split("## The sealed table: seeds 20000..20003")[1]
    row = next(line for line in table.splitlines() if line.startswith("| PushCube-v1 | dit | model |"))
    # the fake: plans 3/4, base 1/4, per training seed; 4 pooled pairs per seed, +2 each
    assert row == "| PushCube-v1 | dit | model | seed 0: 3/4, seed 1: 3/4 | 75% ± 0 | +4 / -0 (p = 0.12) | 0 |"
    ledger = json.loads((tmp_path / "results/maniskill/PushCube-v1/sealed_ledger.json").read_text())
    assert [r["stage"] for r in ledger["runs"]] == sealed and ledger["runs"][0]["episodes"] == 4
    # a sealed stage run again (its settings changed): both runs listed, the last counted, the earlier named
    _run(tmp_path, dataclasses.replace(config, sealed_episodes=3))
    ledger = json.loads((tmp_path / "results/maniskill/PushCube-v1/sealed_ledger.json").read_text())
    assert len(ledger["runs"]) == 2 * len(sealed)
    report = (tmp_path / "results/maniskill.md").read_text()
    # one earlier run per training seed
    assert "| PushCube-v1 | dit | model | seed 0: 3/4, seed 1: 3/4 | 75% ± 0 | +4 / -0 (p = 0.12) | 2 |" in report
    # a later run without --sealed (make reproduce-maniskill) keeps the sealed table in the report
    again = _run(tmp_path, dataclasses.replace(config, sealed_episodes=3, sealed=False)).read_text()
    assert "| PushCube-v1 | dit | model | seed 0: 3/4, seed 1: 3/4 | 75% ± 0 | +4 / -0 (p = 0.12) | 2 |" in again


@pytest.mark.recipes
def test_by_default_the_model_arm_runs_the_oracle_arms_policy_and_snaps_a_goal_models_plans(tmp_path):
    config = stages.ReproduceConfig(tasks=("PickCube-v1",), policies=("dit",), ratios=(), sealed=True,
                                    headline=(("PickCube-v1", "dit"),), training_seeds=(0, 1))
    work = tmp_path / "work"
    planned = {s.name: s for s in stages.plan_stages(config, "PickCube-v1", work)}
    trainings = [name for name in planned if name.startswith("policy-")]
    # no policy learns the world model's plans; the oracle arm's policy gets the headline's second seed
    assert trainings == ["policy-dit-none", "policy-dit-oracle", "policy-dit-none-seed1", "policy-dit-oracle-seed1"]
    assert "plan-flows" not in planned  # nor are its flows made
    model_arm = planned["eval-dit-model"].commands[0]
    assert _arg(model_arm, "--policy") == work / "PickCube-v1/policy/dit-oracle"
    assert "--snap-goal" in model_arm and "--plan-error" in model_arm  # the pick-goal world model reads a goal
    assert planned["eval-dit-model"].needs[0] is planned["policy-dit-oracle"]
    sealed = planned["sealed-dit-model-seed1"]
    assert _arg(sealed.commands[0], "--policy") == work / "PickCube-v1/policy/dit-oracle-seed1"
    assert sealed.needs[0] is planned["policy-dit-oracle-seed1"]
    push = {s.name: s for s in stages.plan_stages(stages.ReproduceConfig(tasks=("PushCube-v1",)), "PushCube-v1",
                                                  work)}
    assert "--snap-goal" not in push["eval-dit-model"].commands[0]  # the push recipe reads no goal


@pytest.mark.recipes
@pytest.mark.parametrize("task", ["PushCube-v1", "PickCube-v1", "StackCube-v1"])
def test_every_tasks_sealed_table_has_all_six_arms_and_the_headline_arms_three_training_seeds(tmp_path, task):
    config = stages.ReproduceConfig(tasks=(task,), sealed=True)
    sealed = sorted(s.name for s in stages.plan_stages(config, task, tmp_path) if s.name.startswith("sealed-"))
    arms = [f"sealed-{policy}-{flow}" for policy in ("dit", "dp") for flow in ("model", "none", "oracle")]
    seeded = [f"sealed-dit-{flow}-seed{seed}" for flow in ("model", "none") for seed in (1, 2)]
    assert sealed == sorted(arms + seeded)


def test_the_plan_arms_replan_every_chunk_and_the_ablation_pairs_the_other_rules_against_it(tmp_path, fake):
    import dataclasses

    config = dataclasses.replace(CONFIG, flows=("none", "model", "oracle"), plan_every=1, ratios=(2, 1))
    planned = {s.name: s for s in stages.plan_stages(config, "PushCube-v1", tmp_path / "work")}
    rule = ["--replan", "every", "--replan-every", "1", "--replan-unit", "chunk"]
    for arm in ("model", "oracle"):
        assert planned[f"eval-dp-{arm}"].commands[0][-6:] == rule
    assert "--replan" not in planned["eval-dp-none"].commands[0]  # a base policy gets no plans to renew
    ablation = [name for name in planned if name.startswith("eval-dp-model-")]
    assert ablation == ["eval-dp-model-r2", "eval-dp-model-atomic"]
    assert "--replan" not in planned["eval-dp-model-atomic"].commands[0]
    assert planned["eval-dp-model-r2"].commands[0].count("--replan-every") == 1
    report = _run(tmp_path, config).read_text()
    assert "the plan arms get a new plan every 1 action chunk(s)" in report
    table = report.split("## The fast/slow ratio r")[1].splitlines()
    assert next(line for line in table if line.startswith("| 1 (the table's rule) |")).startswith(
        "| 1 (the table's rule) | 4/4 = 100% |")  # the fake: r = 1 solves everything
    assert "+0 / -1 (p = 1.00)" in next(line for line in table if line.startswith("| atomic |"))


@pytest.mark.recipes
def test_a_fix_of_a_tasks_frames_reruns_every_collect_of_that_task(tmp_path):
    config = stages.ReproduceConfig(tasks=("PickCube-v1",), policies=("dit",), flows=("none", "model"))
    collects = [s for s in stages.plan_stages(config, "PickCube-v1", tmp_path) if s.commands[0][0] == "collect"]
    assert sorted(s.name for s in collects) == ["collect", "test-demos", "world-demos"]
    assert all(s.settings(tmp_path)["defaults"] == stages.FRAME_FIXES["PickCube-v1"] for s in collects)


def test_an_evals_part_files_of_other_settings_are_moved_aside_with_it(tmp_path, fake):
    _run(tmp_path)
    work = (tmp_path / "work").resolve()
    stage = next(s for s in stages.plan_stages(CONFIG, "PushCube-v1", work) if s.name == "eval-dp-model")
    part = stage.output.with_name(f"{stage.output.stem}.part0{stage.output.suffix}")
    part.write_text('{"meta": {"policy": "earlier weights"}, "episodes": []}')  # an interrupted earlier run's
    (tmp_path / "results/maniskill/PushCube-v1/eval-dp-model.json").unlink()
    fake.calls.clear()
    _run(tmp_path, only=["eval-dp-model"])
    assert fake.calls == ["eval"] and not part.exists()
    [aside] = part.parent.glob(f"{part.name}.earlier-*")
    assert "earlier weights" in aside.read_text()
    assert len(list(part.parent.glob(f"{stage.output.name}.earlier-*"))) == 1  # the results file too
