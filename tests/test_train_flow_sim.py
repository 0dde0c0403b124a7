"""Training the world model on a real flow file: resume equals uninterrupted; eval and plan run end to end."""

import dataclasses
import json
import shutil

import pytest
import torch
from safetensors.torch import load_file
from tiny import TINY

from roboflow4d.checkpoint import current_state
from roboflow4d.cli import main
from roboflow4d.envs.maniskill import INSTRUCTIONS
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.train import TrainConfig, train_flow

pytestmark = pytest.mark.sim


def _config(**kw):
    return TrainConfig(steps=6, batch_size=4, warmup=2, save_every=3, eval_every=3, log_every=1, **kw)


def test_killed_and_resumed_training_ends_where_an_uninterrupted_run_does(push_flows, tmp_path):
    straight = train_flow(push_flows, tmp_path / "a", TINY, _config(), progress=False)
    train_flow(push_flows, tmp_path / "b", TINY, _config(), progress=False, stop_after=3)  # "killed" at step 3
    assert json.loads((current_state(tmp_path / "b/checkpoint") / "state.json").read_text())["step"] == 3
    with pytest.raises(RoboFlow4DError, match=r"other settings \(batch_size 4 -> 8\)"):
        train_flow(push_flows, tmp_path / "b", TINY, dataclasses.replace(_config(), batch_size=8), progress=False)
    assert json.loads((tmp_path / "b/train_config.json").read_text())["train"]["batch_size"] == 4  # untouched
    other = tmp_path / "other_flows.h5"
    shutil.copy(push_flows, other)
    with pytest.raises(RoboFlow4DError, match=r"trained on other inputs \(--flows '.*', now '.*other_flows"):
        train_flow(other, tmp_path / "b", TINY, _config(), progress=False)
    assert json.loads((tmp_path / "b/train_config.json").read_text())["flows"] == str(push_flows)  # untouched
    resumed = train_flow(push_flows, tmp_path / "b", TINY, _config(), progress=False)
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    steps = [json.loads(line)["step"] for line in (tmp_path / "b/metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert "val_total" in json.loads((tmp_path / "b/metrics.jsonl").read_text().splitlines()[-1])


@pytest.fixture(scope="module")
def tiny_model(push_flows, tmp_path_factory):
    return train_flow(push_flows, tmp_path_factory.mktemp("run"), TINY, _config(), progress=False)


def test_eval_flow_reports_the_model_beside_both_baselines(tiny_model, push_flows, tmp_path):
    model = tiny_model
    out = tmp_path / "eval.json"
    assert main(["eval-flow", "--model", str(model), "--flows", str(push_flows), "--max-samples", "8",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("horizon_l2", "ade"):
        assert result[key] > 0 and result["static"][key] > 0 and result["mean_motion"][key] > 0
    assert result["static"]["ade"] < result["static"]["horizon_l2"]  # static error grows towards the goal
    # the numbers, computed here from the flow file's first 8 validation samples and the model's plans of them
    from roboflow4d.data.dataset import FlowDataset, collate_samples
    from roboflow4d.model.roboflow4d import RoboFlow4D

    val = collate_samples([FlowDataset(push_flows, "val")[i] for i in range(8)])
    true = val["flow"]
    static = torch.linalg.norm(true[:, :, -1] - true[:, :, :1].squeeze(2), dim=-1).mean()
    assert result["static"]["horizon_l2"] == pytest.approx(static.item(), rel=1e-5)
    plans = RoboFlow4D.from_pretrained(model).plan(val["images"], val["instruction"], val["query_uv"],
                                                    generator=torch.Generator().manual_seed(0))[:, 0]
    assert result["horizon_l2"] == pytest.approx(torch.linalg.norm(plans[:, :, -1] - true[:, :, -1], dim=-1)
                                                 .mean().item(), rel=1e-5)
    assert len(result["inputs"]["weights"]) == 16 and len(result["inputs"]["flows_sha256"]) == 16  # named
    assert result["samples"] == 8  # exactly: the last batch is cut
    assert result["inputs"]["flows"] == str(push_flows) and result["machine"]
    saved = json.loads((model / "config.json").read_text())
    assert saved["trained_on"] == {"instructions": [INSTRUCTIONS["PushCube-v1"]]}  # what eval checks the env by


def test_eval_flow_on_a_sealed_test_file_takes_the_mean_motion_from_the_training_file_or_leaves_it_out(
        tiny_model, push_demos, push_flows, tmp_path):
    from roboflow4d.config import FlowConfig
    from roboflow4d.data.flows import make_flows
    from roboflow4d.evaluate.flow_metrics import evaluate_flow

    test = tmp_path / "test.h5"
    make_flows([push_demos], test, FlowConfig(), test=True, progress=False)
    alone = evaluate_flow(tiny_model, test, split="test", max_samples=4, progress=False)
    assert alone["split"] == "test" and alone["mean_motion"] is None and alone["mean_motion_from"] is None
    beside = evaluate_flow(tiny_model, test, split="test", max_samples=4, progress=False, train_flows=push_flows)
    assert beside["mean_motion"]["horizon_l2"] > 0 and beside["mean_motion_from"] == str(push_flows)
    assert beside["horizon_l2"] == alone["horizon_l2"] and beside["samples"] == 4 and beside["episodes"] >= 1
    other = tmp_path / "k4.h5"
    make_flows([push_demos], other, FlowConfig(num_keyframes=4), test=True, progress=False)
    with pytest.raises(RoboFlow4DError, match=r"k4.h5 has N=\d+, K=4, history=\d+; .* was trained on N=\d+, K=10, "
                                              "history=\\d+: evaluate it on a flow file made with its make-flows"):
        evaluate_flow(tiny_model, other, split="test", progress=False)


def test_eval_flow_writes_under_outputs_not_into_the_model_it_reads(tiny_model, push_flows, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tiny_model.iterdir())
    args = ["eval-flow", "--model", str(tiny_model), "--flows", str(push_flows), "--max-samples", "4"]
    assert main(args) == 0
    assert sorted(p.name for p in tiny_model.iterdir()) == before
    written = tmp_path / "outputs/eval-flow" / f"{tiny_model.parent.name}_{push_flows.stem}_val.json"
    assert json.loads(written.read_text())["samples"] == 4
    assert main([*args[:-1], "8"]) == 2  # the same --out, other inputs: refused, the record kept
    assert json.loads(written.read_text())["samples"] == 4


def test_plan_from_image_files(tiny_model, push_flows, tmp_path, capsys):
    import h5py
    import numpy as np
    from PIL import Image

    with h5py.File(push_flows) as f:
        frames, uv = f["episodes/0/rgb"][:2], f["query_uv"][1]
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(tmp_path / f"f{i}.png")
    n = len(uv)  # the model takes N and K from the flow file it was trained on
    (tmp_path / "points.json").write_text(json.dumps(uv.tolist()))
    out = tmp_path / "plan.json"
    args = ["plan", "--model", str(tiny_model), "--image", str(tmp_path / "f1.png"), "--history",
            str(tmp_path / "f0.png"), "--instruction", "push the cube to the goal region", "--out", str(out)]
    assert main([*args, "--points", str(tmp_path / "points.json")]) == 0
    plan = json.loads(out.read_text())
    assert plan["shape"] == [1, n, 10, 3] and plan["with_points"] and plan["latency_s"] > 0
    assert np.isfinite(np.array(plan["flow"])).all()
    (tmp_path / "bad.json").write_text(json.dumps([[1, 2]]))
    assert main([*args, "--points", str(tmp_path / "bad.json")]) == 2
    assert f"the model plans for {n} points, the file has 1" in capsys.readouterr().err


def test_training_refuses_instructions_its_text_encoder_would_read_alike_before_writing_anything(push_flows,
                                                                                                 tmp_path):
    import h5py
    import numpy as np

    flows = tmp_path / "two_tasks.h5"
    shutil.copy(push_flows, flows)
    with h5py.File(flows, "r+") as f:  # two LIBERO-Spatial tasks, alike in their first 31 bytes
        one, other = ("pick up the black bowl next to the ramekin and place it on the plate",
                      "pick up the black bowl next to the cookie box and place it on the plate")
        names = np.where(np.arange(len(f["episode"])) % 2 == 0, one, other)
        f["instruction"][...] = names.astype(object)
    with pytest.raises(RoboFlow4DError, match=r"read the same to the world model's text encoder .* "
                                              r"--set text_max_length=72 or more"):
        train_flow(flows, tmp_path / "run", TINY, _config(), progress=False)
    assert not (tmp_path / "run").exists()
    train_flow(flows, tmp_path / "long", TINY.replace(text_max_length=72), dataclasses.replace(_config(), steps=1),
               progress=False)  # long enough: it trains
