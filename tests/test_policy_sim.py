"""Policies on real ManiSkill3 demonstrations: the samples, the plan sources, train-policy and eval-policy."""

import json

import h5py
import numpy as np
import pytest
import torch
from tiny import TINY as TINY_MODEL
from tiny import TINY_POLICY

from roboflow4d.cli import main
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.envs.maniskill import INSTRUCTIONS
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.policy.data import PolicyDataset
from roboflow4d.policy.train import evaluate_policy, train_policy
from roboflow4d.training import TrainConfig

pytestmark = pytest.mark.sim

CONFIG = TINY_POLICY.replace(action_dim=8, state_dim=16, num_points=32, num_keyframes=10)


def test_samples_hold_the_observed_history_the_padded_chunk_and_a_recent_plan(push_demos, push_flows):
    data = PolicyDataset(push_demos, "all", CONFIG.replace(use_flow=True), flows=push_flows, max_plan_age=4)
    episodes = [read_episode(p) for p in episode_files(push_demos)]
    assert len(data) == sum(e.num_steps for e in episodes)
    first = data[0]
    assert first["images"].shape == (2, 3, 32, 32) and first["state"].shape == (2, 16)
    torch.testing.assert_close(first["images"][0], first["images"][1])  # frame 0 repeated before the start
    last = data[episodes[0].num_steps - 1]
    true_last = torch.from_numpy(episodes[0].actions[-1])
    assert torch.equal(last["actions"], true_last.expand(8, -1))  # the last action repeated past the end
    with h5py.File(push_flows) as f:
        start, end = f["start_t"][()], f["keyframe_t"][:, -1]
        for j, (e, t) in enumerate(data.samples):
            i = data.plan_index[j]
            if i >= 0:
                assert f["episode"][i] == e and t - 4 <= start[i] <= t <= end[i]
                assert torch.equal(data[j]["plan"], torch.from_numpy(f["flow"][i]))
    assert (data.plan_index >= 0).mean() > 0.8


def test_the_split_follows_the_flow_file(push_demos, push_flows):
    with h5py.File(push_flows) as f:
        val_names = [f[f"episodes/{i}"].attrs["name"] for i in range(2) if f[f"episodes/{i}"].attrs["split"] == "val"]
    val = PolicyDataset(push_demos, "val", CONFIG.replace(use_flow=True), flows=push_flows)
    assert len(val_names) == 1
    stem = val_names[0].split("/")[-1]
    assert val.instructions and len(val) == read_episode(push_demos / f"{stem}.h5").num_steps


def test_several_demo_folders_make_one_dataset_each_episode_with_its_own_flows(push_demos, tmp_path):
    """A multi-task policy's demos: one folder per task. Episodes of the same file name in two folders are told
    apart by their folder, as the flow file names them."""
    import shutil

    from roboflow4d.config import FlowConfig
    from roboflow4d.data.flows import make_flows

    first, second = episode_files(push_demos)
    (tmp_path / "task_0").mkdir()
    (tmp_path / "task_1").mkdir()
    shutil.copy(first, tmp_path / "task_0" / first.name)
    shutil.copy(second, tmp_path / "task_1" / first.name)  # the same stem in the other folder
    folders = [tmp_path / "task_0", tmp_path / "task_1"]
    flows = tmp_path / "flows.h5"
    make_flows(folders, flows, FlowConfig(val_fraction=0.5), progress=False)
    data = PolicyDataset(folders, "all", CONFIG.replace(use_flow=True), flows=flows)
    steps = [read_episode(p).num_steps for p in (first, second)]
    assert len(data) == sum(steps) and len(data.images) == 2
    with h5py.File(flows) as f:
        names = [n.decode() for n in f["episode_names"][()]]
        used = {int(f["episode"][i]) for i in data.plan_index[steps[0]:] if i >= 0}
    assert names == [f"task_0/{first.stem}", f"task_1/{first.stem}"] and used == {1}
    with pytest.raises(RoboFlow4DError, match="has no flows for 2 of these demos"):
        PolicyDataset([tmp_path / "task_0", push_demos], "all", CONFIG.replace(use_flow=True), flows=flows)


def _train(**kw):
    return TrainConfig(steps=4, batch_size=8, warmup=1, save_every=2, eval_every=2, log_every=1, **kw)


@pytest.mark.parametrize("denoiser", ["dp", "dit"])
def test_train_and_eval_policy_end_to_end_with_oracle_flows(push_demos, push_flows, tmp_path, denoiser):
    folder = train_policy(push_demos, tmp_path, CONFIG.replace(denoiser=denoiser), _train(), flow="oracle",
                          flows=push_flows, progress=False)
    assert (folder / "policy.safetensors").is_file()
    saved = json.loads((folder / "policy_config.json").read_text())
    assert saved["trained_on"] == {"instructions": [INSTRUCTIONS["PushCube-v1"]]}  # what eval checks the env by
    result = evaluate_policy(tmp_path, progress=False)
    assert result["flow"] == "oracle" and result["samples"] > 10
    assert np.isfinite(result["mse"]) and result["mse"] > 0
    assert evaluate_policy(tmp_path, progress=False) == result  # seeded: the same numbers again
    assert evaluate_policy(tmp_path, max_samples=5, progress=False)["samples"] == 5


def test_eval_policy_measures_the_squared_error_in_the_normalised_action_space(push_demos, push_flows, tmp_path,
                                                                              monkeypatch):
    """Whatever the data: a policy predicting the constant c (normalised) everywhere has error E[(c - y)^2],
    so c = 1 and c = -1 together exceed twice c = 0 by exactly 2, for the executed and for the whole chunk."""
    from roboflow4d.policy.policy import FlowPolicy

    train_policy(push_demos, tmp_path, CONFIG, _train(), progress=False)

    def errors(c: float) -> dict:
        def constant(self, cond, *, steps=None, generator=None):
            shape = (cond.shape[0], self.config.pred_horizon, self.config.action_dim)
            return self.actions.denormalise(torch.full(shape, c))

        monkeypatch.setattr(FlowPolicy, "predict_from_condition", constant)
        return evaluate_policy(tmp_path, progress=False)

    low, zero, high = errors(-1.0), errors(0.0), errors(1.0)
    for key in ("mse", "mse_full"):
        assert high[key] + low[key] - 2 * zero[key] == pytest.approx(2.0, abs=1e-3)  # float32 round trips
        assert zero[key] > 0  # E[y^2]


def test_model_plans_are_cached_once_and_a_foreign_cache_is_refused(push_demos, push_flows, tmp_path):

    from roboflow4d.model.train import train_flow

    world = train_flow(push_flows, tmp_path / "world", TINY_MODEL, _train(), progress=False)
    run = tmp_path / "policy"
    train_policy(push_demos, run, CONFIG, _train(), flow=f"model:{world}", flows=push_flows, progress=False)
    with h5py.File(run / "plans.h5") as f, h5py.File(push_flows) as g:
        assert f["plans"].shape == g["flow"].shape
        assert not np.allclose(f["plans"][()], g["flow"][()])  # the model's plans, not the ground truth
    other = train_flow(push_flows, tmp_path / "world2", TINY_MODEL, _train(seed=1), progress=False)
    with pytest.raises(RoboFlow4DError, match="plans of another model"):
        train_policy(push_demos, run, CONFIG, _train(), flow=f"model:{other}", flows=push_flows, progress=False)
    # eval-policy only reads the run: its plans, once gone, are made again elsewhere, not into the run
    (run / "plans.h5").unlink()
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    assert evaluate_policy(run, progress=False)["samples"] > 10
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


def test_the_command_line_names_what_a_flow_policy_is_missing(push_demos, tmp_path, capsys):
    assert main(["train-policy", "--demos", str(push_demos), "--flow", "oracle", "--out", str(tmp_path)]) == 2
    assert "needs --flows" in capsys.readouterr().err
    assert main(["train-policy", "--demos", str(push_demos), "--flow", "magic", "--out", str(tmp_path)]) == 2
    assert "none, oracle or model:DIR" in capsys.readouterr().err


def test_killed_and_resumed_policy_training_ends_where_an_uninterrupted_run_does(push_demos, push_flows, tmp_path):
    from safetensors.torch import load_file

    config = CONFIG.replace(denoiser="dp")  # its UNet widths are a tuple: the saved JSON holds a list
    straight = train_policy(push_demos, tmp_path / "a", config, _train(), flow="oracle", flows=push_flows,
                            progress=False)
    train_policy(push_demos, tmp_path / "b", config, _train(), flow="oracle", flows=push_flows, progress=False,
                 stop_after=2)
    saved = (tmp_path / "b/train_config.json").read_text()
    other = tmp_path / "other_flows.h5"
    other.write_bytes(push_flows.read_bytes())
    with pytest.raises(RoboFlow4DError, match=r"other inputs"):  # a resume on other data is refused
        train_policy(push_demos, tmp_path / "b", config, _train(), flow="oracle", flows=other, progress=False)
    with pytest.raises(RoboFlow4DError, match=r"other settings"):
        train_policy(push_demos, tmp_path / "b", config, _train(seed=1), flow="oracle", flows=push_flows,
                     progress=False)
    assert (tmp_path / "b/train_config.json").read_text() == saved  # untouched
    resumed = train_policy(push_demos, tmp_path / "b", config, _train(), flow="oracle", flows=push_flows,
                           progress=False)
    a, b = load_file(str(straight / "policy.safetensors")), load_file(str(resumed / "policy.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
