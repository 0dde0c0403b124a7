"""The reproduction's driver: runs each missing stage under its lock, records it, then writes the report."""

from __future__ import annotations

import contextlib
import json
import platform
import sys
import time
from pathlib import Path

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import write_json
from roboflow4d.processes import exclusive, run_child, sigterm_exits
from roboflow4d.reproduce.stages import (
    SEALED_PREFIX,
    ReproduceConfig,
    Stage,
    _flows_summary,
    _marker,
    _small,
    _unfinished,
    _views_summary,
    claim_output,
    current_record,
    ledger_path,
    plan_stages,
    portable,
    record_path,
)


def run_stage(stage: Stage, results: Path, work: Path, *, dry_run: bool = False, log=print) -> None:
    log(f"[{stage.task}] {stage.name}: " + " ; ".join("roboflow4d " + " ".join(c) for c in stage.commands))
    if dry_run:
        return
    claim_output(stage, work, log)
    start = time.time()
    for command in stage.commands:
        returncode = run_child([sys.executable, "-m", "roboflow4d.cli", *command])
        if returncode != 0:
            raise RoboFlow4DError(f"stage {stage.task}/{stage.name} failed (exit {returncode}): "
                                  f"roboflow4d {' '.join(command)}; fix it and re-run, finished stages are kept")
    if stage.commands[-1][0] == "make-flows":
        _flows_summary(stage.artifact, stage.result_file)
    elif stage.commands[-1][0] == "goal-views":
        _views_summary(stage.artifact, stage.result_file)
    run = {"seconds": time.time() - start, "machine": f"{platform.machine()}, {_cores()} cores, {platform.system()}",
           "date": time.strftime("%Y-%m-%d")}
    result = portable(_small(json.loads(stage.result_file.read_text())), work)
    earlier = current_record(results, stage, work)
    if earlier is not None and earlier.get("result") == result:  # both as read from JSON
        # rebuilt (a fresh machine) to the very same result: the record keeps its first run and lists this one
        record = {**earlier, "rebuilt": [*earlier.get("rebuilt", []), run]}
    else:
        record = {"task": stage.task, "stage": stage.name, "settings": stage.settings(work), "result": result, **run}
    write_json(record_path(results, stage), record)
    if stage.name.startswith(SEALED_PREFIX):
        add_to_ledger(results, stage, record)
    if stage.output is not None:
        _marker(stage.output).unlink(missing_ok=True)


def add_to_ledger(results: Path, stage: Stage, record: dict) -> None:
    """List a run on the sealed seeds in the task's ledger: every one stays listed, and the table counts the
    last run of each stage (the report names the earlier ones beside it)."""
    path = ledger_path(results, stage.task)
    runs = json.loads(path.read_text())["runs"] if path.is_file() else []
    episodes = record["result"].get("episodes", [])
    runs.append({"stage": stage.name, "date": record["date"], "successes": sum(bool(e["success"]) for e in episodes),
                 "episodes": len(episodes), "weights_sha256": record["result"].get("meta", {}).get("weights_sha256")})
    write_json(path, {"task": stage.task, "runs": runs})


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def ensure(stage: Stage, results: Path, work: Path, *, need_artifact: bool, dry_run: bool, ran: set[str],
           log=print, rerun: frozenset[str] = frozenset()) -> None:
    """Make ``stage`` recorded (and, when ``need_artifact``, its outputs present), running what is missing;
    ``ran`` holds the stages run (or, in a dry run, listed) by this invocation; a stage named in ``rerun``
    (NAME or TASK/NAME) runs once more whatever its record."""
    key = f"{stage.task}/{stage.name}"
    forced = stage.name in rerun or key in rerun

    def done() -> bool:
        if forced and key not in ran:
            return False
        recorded = current_record(results, stage, work) is not None
        present = stage.artifact.exists() and not _unfinished(stage)  # e.g. demos still being collected
        return key in ran or recorded and (not need_artifact or present)

    if done():
        return
    for dep in stage.needs:
        ensure(dep, results, work, need_artifact=True, dry_run=dry_run, ran=ran, log=log, rerun=rerun)
    with _stage_lock(stage, log, dry_run=dry_run):
        if done():  # another driver ran it while this one waited
            return
        run_stage(stage, results, work, dry_run=dry_run, log=log)
    ran.add(key)


@contextlib.contextmanager
def _stage_lock(stage: Stage, log=print, *, dry_run: bool = False):
    """Held while a driver runs ``stage``: a lock file beside its output (none for a dry run or a stage
    without output). Taking it waits, with a word, for another driver running the same stage."""
    if dry_run or stage.output is None:
        yield
        return
    with exclusive(stage.output.with_name(stage.output.name + ".lock"),
                   lambda: log(f"[{stage.task}] {stage.name}: another driver is running this stage; waiting for it")):
        yield


def reproduce(config: ReproduceConfig, work: Path, results: Path, *, only: list[str] | None = None,
              rerun: list[str] | None = None, dry_run: bool = False, log=print) -> Path:
    """Run every missing stage (``only``: stage names or TASK/STAGE to restrict to; ``rerun``: stages to run
    again though recorded, e.g. an evaluation of a model trained again since), then the report."""
    work, results = Path(work).resolve(), Path(results)
    ran: set[str] = set()
    again = frozenset(rerun or ())
    with sigterm_exits():
        for task in config.tasks:
            for stage in plan_stages(config, task, work):
                if only and stage.name not in only and f"{task}/{stage.name}" not in only and task not in only:
                    continue
                ensure(stage, results, work, need_artifact=False, dry_run=dry_run, ran=ran, log=log, rerun=again)
    from roboflow4d.reproduce.report import write_report

    return write_report(config, work, results)
