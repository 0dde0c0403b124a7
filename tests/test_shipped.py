"""The shipped checkpoints give the outputs they were shipped with, on a stored real observation.

The reference (``tests/data/shipped_reference.safetensors``, made by ``scripts/shipped_reference.py``): two
history frames of a PushCube-v1 episode, the policy's state there, the world model's plan (sampling seed 0)
and the policy's action chunk on that plan (seed 0). A change to the model code that changes what a
shipped checkpoint computes fails here.
"""

from pathlib import Path

import torch
from safetensors.torch import load_file

from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.policy.policy import FlowPolicy

ROOT = Path(__file__).parents[1]
REFERENCE = load_file(str(Path(__file__).parent / "data" / "shipped_reference.safetensors"))
TOLERANCE = 1e-4  # metres for the plan (0.1 mm), action units for the chunk: float rounding across CPUs


def _observation() -> tuple[torch.Tensor, list[str]]:
    images = REFERENCE["rgb"].permute(0, 3, 1, 2)[None].float() / 255.0
    return images, [bytes(REFERENCE["instruction"].tolist()).decode()]


def test_the_shipped_world_model_plans_as_it_was_shipped():
    model = RoboFlow4D.from_pretrained(ROOT / "checkpoints" / "pushcube-cpu-tiny")
    images, instruction = _observation()
    plan = model.plan(images, instruction, generator=torch.Generator().manual_seed(0))[0, 0]
    torch.testing.assert_close(plan, REFERENCE["plan"], atol=TOLERANCE, rtol=0)
    # the plan moves the points: a reference of a model that plans nothing would pass the line above too
    assert (plan[:, -1] - plan[:, 0]).norm(dim=-1).mean() > 0.01


def _acts_as_shipped(folder: str, images: torch.Tensor, reference: dict) -> None:
    """The shipped policy's chunk on the stored plan is the stored chunk, and it follows the plan."""
    policy = FlowPolicy.from_pretrained(ROOT / "checkpoints" / folder)
    observation = {"images": images, "state": reference["state"][None]}
    chunk = policy.act(observation, reference["plan"][None], generator=torch.Generator().manual_seed(0))[0]
    torch.testing.assert_close(chunk, reference["chunk"], atol=TOLERANCE, rtol=0)
    other = policy.act(observation, reference["plan"][None] + 0.05, generator=torch.Generator().manual_seed(0))[0]
    assert (other - chunk).abs().max() > 10 * TOLERANCE  # the chunk follows the plan


def test_the_shipped_policy_acts_as_it_was_shipped():
    _acts_as_shipped("pushcube-dp-cpu-tiny", _observation()[0], REFERENCE)


def test_loading_a_model_warns_of_nothing(capfd):
    RoboFlow4D.from_pretrained(ROOT / "checkpoints" / "pushcube-cpu-tiny")
    err = capfd.readouterr().err
    assert "token_id" not in err and "Warning" not in err, err


PICK = load_file(str(Path(__file__).parent / "data" / "shipped_reference_pickcube.safetensors"))


def _pick_inputs() -> tuple[torch.Tensor, list[str], torch.Tensor]:
    history = PICK["history"].permute(0, 3, 1, 2)[None].float() / 255.0
    return history, [bytes(PICK["instruction"].tolist()).decode()], PICK["query_uv"][None]


def test_the_shipped_pickcube_world_model_plans_a_carry_as_it_was_shipped_near_the_truth():
    model = RoboFlow4D.from_pretrained(ROOT / "checkpoints" / "pickcube-pick-goal")
    history, instruction, uv = _pick_inputs()
    plan = model.plan(history, instruction, uv, snap=True, generator=torch.Generator().manual_seed(0))[0, 0]
    torch.testing.assert_close(plan, PICK["plan"], atol=TOLERANCE, rtol=0)
    torch.testing.assert_close(plan[:, -1].mean(0), model.read_goal(history, instruction, uv)[0], atol=1e-5,
                               rtol=0)  # the loop's plans end at the goal the model reads
    # a real carry sample, to a goal 23 cm up: the plan ends nearer where the points went than the static
    # baseline (9.9 against 17.3 cm; the goal is read 9 cm low, the height shortfall of the diagnostics page;
    # over the sealed test file the model is at 1/3.6 of static, eval_test.json)
    truth = PICK["flow"]
    error, static = ((x[:, -1] - truth[:, -1]).norm(dim=-1).mean() for x in (plan, truth[:, :1].expand_as(truth)))
    assert static > 0.15 and error < 0.6 * static, (error, static)


def test_the_shipped_pickcube_policy_acts_as_it_was_shipped():
    _acts_as_shipped("pickcube-dit-cpu-tiny", PICK["rgb"].permute(0, 3, 1, 2)[None].float() / 255.0, PICK)


def test_plan_with_snap_goal_ends_the_shipped_pickcube_plan_at_its_reading(tmp_path, capsys):
    import json

    from PIL import Image

    from roboflow4d.cli import main

    paths = []
    for i, frame in enumerate(PICK["history"].numpy()):
        paths.append(tmp_path / f"frame{i}.png")
        Image.fromarray(frame).save(paths[-1])
    (tmp_path / "points.json").write_text(json.dumps(PICK["query_uv"].tolist()))
    instruction = bytes(PICK["instruction"].tolist()).decode()
    args = ["plan", "--model", str(ROOT / "checkpoints" / "pickcube-pick-goal"), "--history", str(paths[0]),
            "--image", str(paths[1]), "--instruction", instruction, "--points", str(tmp_path / "points.json")]
    assert main([*args, "--snap-goal", "--out", str(tmp_path / "plan.json")]) == 0
    flow = torch.tensor(json.loads((tmp_path / "plan.json").read_text())["flow"])[0]
    torch.testing.assert_close(flow, PICK["plan"], atol=TOLERANCE, rtol=0)  # the loop's plan, from image files
    args[2] = str(ROOT / "checkpoints" / "pushcube-cpu-tiny")
    capsys.readouterr()
    assert main([*args[:3], "--image", str(paths[1]), "--instruction", "push the cube to the goal region",
                 "--snap-goal", "--out", str(tmp_path / "push.json")]) != 0
    assert "snapping bends plans onto the goal a model reads: this model reads none" in capsys.readouterr().err
