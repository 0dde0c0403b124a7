"""Long jobs stopped by a signal, as a user or a scheduler stops them. Trainings stopped between two checkpoints
resume to the very weights of an uninterrupted run: SIGTERM (the command says where it resumes from) for
train-flow, SIGKILL (no word, perhaps in the middle of writing a checkpoint) for train-policy. The reproduction's
driver, stopped in the middle of a stage twice, keeps what it finished and makes the rest on the next run."""

import hashlib
import json
import signal

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from stopping import run_cli, stop_when

from roboflow4d.checkpoint import current_state

pytestmark = pytest.mark.sim
STEPS, SAVE_EVERY, STOP_PAST = 24, 4, 9  # the signal comes once step 8's checkpoint is current: between saves


def _saved_step(run) -> int:
    try:
        return json.loads((current_state(run / "checkpoint") / "state.json").read_text())["step"]
    except Exception:  # nothing saved yet, or a save being switched in
        return 0


def _stop_past(args: list[str], run, signum: int) -> tuple[int, str]:
    """Send ``signum`` once the command's saved state is past step ``STOP_PAST - 1``; its exit code and stderr."""
    return stop_when(args, lambda: _saved_step(run) >= STOP_PAST - 1, signum)


def _same_weights(a, b) -> None:
    a, b = load_file(str(a)), load_file(str(b))
    assert a.keys() == b.keys() and a
    for key in a:
        assert torch.equal(a[key], b[key]), key


def _options(out) -> list[str]:
    return ["--out", str(out), "--steps", str(STEPS), "--save-every", str(SAVE_EVERY), "--batch-size", "4",
            "--seed", "0", "--threads", "1"]


def test_train_flow_stopped_by_sigterm_between_saves_resumes_to_the_uninterrupted_weights(push_flows, tmp_path):
    args = ["train-flow", "--flows", str(push_flows)]
    run_cli([*args, *_options(tmp_path / "straight")])
    code, err = _stop_past([*args, *_options(tmp_path / "stopped")], tmp_path / "stopped", signal.SIGTERM)
    assert code == 128 + signal.SIGTERM
    assert "a re-run of the same command resumes from step" in err and not (tmp_path / "stopped/model").exists()
    run_cli([*args, *_options(tmp_path / "stopped")])
    _same_weights(tmp_path / "straight/model/model.safetensors", tmp_path / "stopped/model/model.safetensors")


def test_train_policy_killed_between_saves_resumes_to_the_uninterrupted_weights(push_demos, tmp_path):
    args = ["train-policy", "--demos", str(push_demos), "--policy", "dp", "--flow", "none"]
    run_cli([*args, *_options(tmp_path / "straight")])
    code, _ = _stop_past([*args, *_options(tmp_path / "killed")], tmp_path / "killed", signal.SIGKILL)
    assert code == -signal.SIGKILL and _saved_step(tmp_path / "killed") < STEPS
    run_cli([*args, *_options(tmp_path / "killed")])
    _same_weights(tmp_path / "straight/model/policy.safetensors", tmp_path / "killed/model/policy.safetensors")


def _stop_when(args: list[str], ready) -> None:
    code, err = stop_when(args, ready)
    assert code == 128 + signal.SIGTERM, err[-2000:]


def _digests(folder) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.h5"))}


def test_reproduce_stopped_in_two_stages_keeps_what_it_finished_and_makes_the_rest(push_demos, tmp_path):
    """``roboflow4d reproduce`` on real commands (PushCube, 2 demos, the base DP arm), stopped by SIGTERM while
    collecting, then while training the policy; the third run trains and evaluates, and its demos are those of
    an uninterrupted collect."""
    from roboflow4d.data.episodes import episode_files, read_episode

    work, results = tmp_path / "work", tmp_path / "results"
    args = ["reproduce", "--work", str(work), "--results", str(results), "--tasks", "PushCube-v1", "--demos", "2",
            "--episodes", "1", "--policy-steps", "4", "--threads", "1", "--only", "eval-dp-none"]
    demos, records = work / "PushCube-v1" / "demos", results / "PushCube-v1"
    _stop_when(args, lambda: (demos / "episode_000000.h5").is_file())
    assert not (records / "collect.json").exists() and (demos.parent / "demos.stage.json").is_file()  # unfinished
    _stop_when(args, lambda: (work / "PushCube-v1" / "policy" / "dp-none").is_dir())
    assert {p.name for p in records.glob("*.json")} == {"collect.json", "flows.json"}
    collected = _digests(demos)
    done = run_cli(args)
    ran = [line.split("]")[1].split(":")[0].strip() for line in done.stdout.splitlines()
           if line.startswith("[PushCube-v1]")]
    assert ran == ["policy-dp-none", "eval-dp-none"], done.stdout[-2000:]
    assert _digests(demos) == collected  # kept, not collected again
    assert len(json.loads((records / "eval-dp-none.json").read_text())["result"]["episodes"]) == 1
    straight = [read_episode(p) for p in episode_files(push_demos)]  # the same two seeds, uninterrupted
    resumed = [read_episode(p) for p in episode_files(demos)]
    assert [e.seed for e in resumed] == [e.seed for e in straight] == [0, 1]
    for a, b in zip(resumed, straight, strict=True):
        assert np.array_equal(a.actions, b.actions)
        assert a.frames.keys() == b.frames.keys()
        for key in a.frames:
            assert np.array_equal(a.frames[key], b.frames[key]), key
