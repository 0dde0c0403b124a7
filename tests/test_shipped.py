"""The shipped checkpoints give the outputs they were shipped with, and are as accurate as when shipped.

Per task with a shipped pair (``roboflow4d.demo.SHIPPED``), two references made by
``scripts/shipped_reference.py``: ``tests/data/shipped_reference_TASK.safetensors``, one real flow sample
(history frames, query points, the true flow) with the world model's plan on it as the loop plans it, and
the policy's action chunk on that plan; and ``shipped_test_set_TASK.safetensors``, 8 samples of the task's
sealed test file with the world model's horizon L2 on each. A change to the model code that changes what a
shipped checkpoint computes fails here, and so does a checkpoint that no longer plans well.
"""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from roboflow4d.demo import CHECKPOINTS, SHIPPED, shipped_pair
from roboflow4d.evaluate.flow_metrics import flow_errors
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.policy.policy import FlowPolicy

DATA = Path(__file__).parent / "data"
TASKS = sorted(SHIPPED)
TOLERANCE = 1e-4  # metres for plans and errors (0.1 mm), action units for the chunk: float rounding across CPUs


def _stored(task: str, kind: str) -> dict[str, torch.Tensor]:
    """The task's reference file, named as scripts/shipped_reference.py names it."""
    return load_file(str(DATA / f"shipped_{kind}_{task.removesuffix('-v1').lower()}.safetensors"))


def _inputs(stored: dict) -> tuple[torch.Tensor, str, torch.Tensor]:
    """The stored history frames as the model takes them, (B, n, 3, H, W) in [0, 1], the instruction, query_uv."""
    history = stored["history"]
    history = history[None] if history.dim() == 4 else history
    return history.movedim(-1, -3).float() / 255.0, bytes(stored["instruction"].tolist()).decode(), stored["query_uv"]


@pytest.mark.parametrize("task", TASKS)
def test_the_shipped_world_model_plans_as_it_was_shipped_near_the_truth(task):
    stored = _stored(task, "reference")
    model = RoboFlow4D.from_pretrained(shipped_pair(task)[0])
    history, instruction, uv = _inputs(stored)
    snap = SHIPPED[task].snap_goal
    plan = model.plan(history, [instruction], uv[None], snap=snap, generator=torch.Generator().manual_seed(0))[0, 0]
    torch.testing.assert_close(plan, stored["plan"], atol=TOLERANCE, rtol=0)
    if snap:  # the loop's plans end at the goal the model reads
        torch.testing.assert_close(plan[:, -1].mean(0), model.read_goal(history, [instruction], uv[None])[0],
                                   atol=1e-5, rtol=0)
    # a real sample whose points move: the plan ends nearer where they went than the static baseline does
    # (a reference of a model that plans nothing would pass the first check too)
    truth = stored["flow"]
    error, static = ((x[:, -1] - truth[:, -1]).norm(dim=-1).mean() for x in (plan, truth[:, :1].expand_as(truth)))
    assert static > 0.05 and error < 0.6 * static, (error, static)


@pytest.mark.parametrize("task", TASKS)
def test_the_shipped_world_model_is_as_accurate_on_stored_test_samples_as_when_shipped(task):
    stored = _stored(task, "test_set")
    model = RoboFlow4D.from_pretrained(shipped_pair(task)[0])
    history, instruction, uv = _inputs(stored)
    plan = model.plan(history, [instruction] * len(history), uv, generator=torch.Generator().manual_seed(0))[:, 0]
    errors = flow_errors(plan, stored["flow"])["horizon_l2"]
    torch.testing.assert_close(errors, stored["horizon_l2"], atol=TOLERANCE, rtol=0)
    static = flow_errors(stored["flow"][:, :, :1].expand_as(stored["flow"]), stored["flow"])["horizon_l2"]
    torch.testing.assert_close(static, stored["static_horizon_l2"], atol=1e-6, rtol=0)  # the stored truth
    assert errors.mean() < 0.4 * static.mean(), (errors.mean(), static.mean())


@pytest.mark.parametrize("task", TASKS)
def test_the_shipped_policy_acts_as_it_was_shipped_and_follows_its_plan(task):
    stored = _stored(task, "reference")
    policy = FlowPolicy.from_pretrained(shipped_pair(task)[1])
    observation = {"images": stored["rgb"].movedim(-1, -3)[None].float() / 255.0, "state": stored["state"][None]}
    chunk = policy.act(observation, stored["plan"][None], generator=torch.Generator().manual_seed(0))[0]
    torch.testing.assert_close(chunk, stored["chunk"], atol=TOLERANCE, rtol=0)
    assert (chunk >= policy.actions.low - 1e-4).all() and (chunk <= policy.actions.high + 1e-4).all()
    other = policy.act(observation, stored["plan"][None] + 0.05, generator=torch.Generator().manual_seed(0))[0]
    assert (other - chunk).abs().max() > 10 * TOLERANCE  # the chunk follows the plan


@pytest.mark.parametrize("task", TASKS)
def test_loading_a_shipped_model_warns_of_nothing(task, capfd):
    RoboFlow4D.from_pretrained(shipped_pair(task)[0])
    err = capfd.readouterr().err
    assert "token_id" not in err and "Warning" not in err, err


def test_plan_with_snap_goal_ends_the_shipped_pickcube_plan_at_its_reading(tmp_path, capsys):
    import json

    from PIL import Image

    from roboflow4d.cli import main

    stored = _stored("PickCube-v1", "reference")
    paths = []
    for i, frame in enumerate(stored["history"].numpy()):
        paths.append(tmp_path / f"frame{i}.png")
        Image.fromarray(frame).save(paths[-1])
    (tmp_path / "points.json").write_text(json.dumps(stored["query_uv"].tolist()))
    instruction = bytes(stored["instruction"].tolist()).decode()
    args = ["plan", "--model", str(shipped_pair("PickCube-v1")[0]), "--history", str(paths[0]),
            "--image", str(paths[1]), "--instruction", instruction, "--points", str(tmp_path / "points.json")]
    assert main([*args, "--snap-goal", "--out", str(tmp_path / "plan.json")]) == 0
    flow = torch.tensor(json.loads((tmp_path / "plan.json").read_text())["flow"])[0]
    torch.testing.assert_close(flow, stored["plan"], atol=TOLERANCE, rtol=0)  # the loop's plan, from image files
    args[2] = str(shipped_pair("PushCube-v1")[0])  # a model that reads no goal
    capsys.readouterr()
    assert main([*args[:3], "--image", str(paths[1]), "--instruction", "push the cube to the goal region",
                 "--snap-goal", "--out", str(tmp_path / "push.json")]) != 0
    assert "snapping bends plans onto the goal a model reads: this model reads none" in capsys.readouterr().err


@pytest.mark.parametrize("folder", sorted(p.name for p in CHECKPOINTS.iterdir() if p.is_dir()))
def test_each_checkpoints_readme_says_what_its_config_and_weights_hold(folder):
    import json
    import re

    path = CHECKPOINTS / folder
    text = " ".join((path / "README.md").read_text().split())
    count = sum(t.numel() for t in load_file(str(next(path.glob("*.safetensors")))).values())
    assert f"{count / 1e6:.2f}M parameters" in text, (folder, count)
    if (path / "config.json").exists():  # a world model
        c = json.loads((path / "config.json").read_text())["model"]
        said = [f"{c['num_points']} points and {c['num_keyframes']} keyframes from {c['history']} frames"]
    else:
        c = json.loads((path / "policy_config.json").read_text())["policy"]
        said = [f"from {c['obs_horizon']} steps", f"{c['pred_horizon']} pd_joint_pos actions, "
                                                   f"{c['action_horizon']} executed"]
    assert set(re.findall(r"(\d+)x(\d+) RGB", text)) == {(str(c["image_size"]),) * 2}, folder
    for phrase in said:
        assert phrase in text, (folder, phrase)
