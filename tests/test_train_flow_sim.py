"""Training the world model on a real flow file: resume equals uninterrupted; eval and plan run end to end."""

import json

import pytest
import torch
from safetensors.torch import load_file
from test_model import TINY

from roboflow4d.cli import main
from roboflow4d.model.train import TrainConfig, train_flow

pytestmark = pytest.mark.sim


def _config(**kw):
    return TrainConfig(steps=6, batch_size=4, warmup=2, save_every=3, eval_every=3, log_every=1, **kw)


def test_killed_and_resumed_training_ends_where_an_uninterrupted_run_does(push_flows, tmp_path):
    straight = train_flow(push_flows, tmp_path / "a", TINY, _config(), progress=False)
    train_flow(push_flows, tmp_path / "b", TINY, _config(), progress=False, stop_after=3)  # "killed" at step 3
    assert json.loads((tmp_path / "b/checkpoint/state.json").read_text())["step"] == 3
    resumed = train_flow(push_flows, tmp_path / "b", TINY, _config(), progress=False)
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    steps = [json.loads(line)["step"] for line in (tmp_path / "b/metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert "val_total" in json.loads((tmp_path / "b/metrics.jsonl").read_text().splitlines()[-1])


def test_eval_flow_reports_the_model_beside_both_baselines(push_flows, tmp_path, capsys):
    model = train_flow(push_flows, tmp_path / "run", TINY, _config(), progress=False)
    out = tmp_path / "eval.json"
    assert main(["eval-flow", "--model", str(model), "--flows", str(push_flows), "--max-samples", "8",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("horizon_l2", "ade"):
        assert result[key] > 0 and result["static"][key] > 0 and result["mean_motion"][key] > 0
    assert result["static"]["ade"] < result["static"]["horizon_l2"]  # static error grows towards the goal
    assert result["samples"] >= 8
