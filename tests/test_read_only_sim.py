"""The documented read-only commands change nothing they read: run against the shipped checkpoints, with their
default outputs (under the working folder's outputs/) or --out elsewhere, they add, remove or change no file
under checkpoints/, nor the flow file they read (nor, in a git checkout, anything git sees)."""

import hashlib
from pathlib import Path

import pytest
from PIL import Image
from safetensors.numpy import load_file

from roboflow4d.cli import main
from roboflow4d.demo import CHECKPOINTS, shipped_pair

DATA = Path(__file__).parent / "data"


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every file under ``root``: its size, modification time and content hash."""
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root.parent)): (p.stat().st_size, p.stat().st_mtime_ns,
                                              hashlib.sha256(p.read_bytes()).hexdigest()) for p in files}


def _git_status() -> str | None:
    """``git status --porcelain`` of the checkout holding checkpoints/ (None outside a git checkout)."""
    import subprocess

    try:
        done = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=CHECKPOINTS.parent,
                              capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout if done.returncode == 0 else None


@pytest.mark.sim
def test_read_only_commands_write_nothing_into_the_shipped_checkpoints_or_their_inputs(push_flows, tmp_path,
                                                                                        monkeypatch, capsys):
    before, git_status = {**_snapshot(CHECKPOINTS), **_snapshot(push_flows)}, _git_status()
    world, policy = (str(p) for p in shipped_pair("PushCube-v1"))
    frames = load_file(str(DATA / "shipped_test_set_pushcube.safetensors"))["history"][0]
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(tmp_path / f"frame{i}.png")
    monkeypatch.chdir(tmp_path)  # the default outputs go under the working folder
    commands = [
        ["plan", "--model", world, "--history", "frame0.png", "--image", "frame1.png",
         "--instruction", "push the cube to the goal region"],
        ["eval-flow", "--model", world, "--flows", str(push_flows), "--split", "val", "--max-samples", "4"],
        ["show-flows", "--flows", str(push_flows)],
        ["info", "--preset", "cpu-tiny"],
        ["eval", "--env", "PushCube-v1", "--policy", policy, "--planner", world, "--episodes", "1",
         "--max-steps", "8", "--out", str(tmp_path / "elsewhere" / "results.json")],
    ]
    for command in commands:
        assert main(command) == 0, command
    # a shipped policy has no training data beside it: eval-policy says so in one line and writes nothing
    assert main(["eval-policy", "--run", policy]) == 2
    assert "is a policy folder without its training data: eval-policy reads a train-policy --out folder" in \
        capsys.readouterr().err
    assert {**_snapshot(CHECKPOINTS), **_snapshot(push_flows)} == before
    if git_status is not None:  # in a git checkout: nothing tracked or untracked changed either
        assert _git_status() == git_status
    assert (tmp_path / "outputs").is_dir() and (tmp_path / "elsewhere" / "results.json").is_file()
