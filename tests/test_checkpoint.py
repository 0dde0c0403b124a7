"""Checkpoints: each save complete before it becomes current; an interrupted save or run loses nothing."""

import json

import pytest
import torch
from safetensors.torch import load_file

import roboflow4d.checkpoint as checkpoint
from roboflow4d.checkpoint import current_state, load_training_state, save_training_state
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.training import TrainConfig, fit


class Toy(torch.nn.Module):
    """The smallest trainable model fit() accepts."""

    def __init__(self, stop_at=None):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(3))
        self.calls, self.stop_at = 0, stop_at

    def loss(self, batch, generator=None):
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt  # what SIGTERM becomes under the command line
        noise = torch.randn(3, generator=generator)
        return {"total": ((self.weight - batch["x"].mean(0) - 0.1 * noise) ** 2).sum()}

    def save_pretrained(self, folder):
        folder.mkdir(parents=True, exist_ok=True)
        from safetensors.torch import save_file

        save_file({"weight": self.weight.detach().contiguous()}, str(folder / "model.safetensors"))


DATA = [{"x": torch.tensor([float(i), 1.0, -1.0])} for i in range(8)]


def _parts(model):
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    return optimizer, scheduler, {"weight": model.weight.detach().clone()}, torch.Generator().manual_seed(0)


def _save(root, model, step):
    optimizer, scheduler, ema, generator = _parts(model)
    return save_training_state(root, model=model, ema=ema, optimizer=optimizer, lr_scheduler=scheduler, step=step,
                               generator=generator, extra={})


def test_a_save_becomes_current_only_when_complete_and_replaces_the_one_before(tmp_path):
    model = Toy()
    _save(tmp_path, model, 1)
    with torch.no_grad():
        model.weight.fill_(2.0)
    second = _save(tmp_path, model, 2)
    assert current_state(tmp_path) == second and sorted(p.name for p in tmp_path.iterdir()) == ["current",
                                                                                               "step-000002"]


def test_a_save_interrupted_half_way_leaves_the_previous_state_whole(tmp_path, monkeypatch):
    model = Toy()
    _save(tmp_path, model, 1)
    real, written = checkpoint.save_file, []

    def dies_on_the_third_piece(tensors, path):
        written.append(path)
        if len(written) == 3:
            raise KeyboardInterrupt
        real(tensors, path)

    monkeypatch.setattr(checkpoint, "save_file", dies_on_the_third_piece)
    with torch.no_grad():
        model.weight.fill_(5.0)
    with pytest.raises(KeyboardInterrupt):
        _save(tmp_path, model, 2)
    state = current_state(tmp_path)
    assert state.name == "step-000001"
    restored = Toy()
    optimizer, scheduler, ema, generator = _parts(restored)
    meta = load_training_state(state, model=restored, ema=ema, optimizer=optimizer, lr_scheduler=scheduler,
                               generator=generator)
    assert meta["step"] == 1 and torch.equal(restored.weight, torch.zeros(3))  # step 1's weights, not step 2's
    monkeypatch.setattr(checkpoint, "save_file", real)
    assert current_state(tmp_path).name == "step-000001"
    assert _save(tmp_path, model, 2).name == "step-000002"  # the half-made folder is replaced


def test_a_checkpoint_from_before_save_folders_is_still_resumed_and_a_bad_pointer_is_named(tmp_path):
    (tmp_path / "state.json").write_text(json.dumps({"step": 7}))
    assert current_state(tmp_path) == tmp_path
    (tmp_path / "current").write_text("step-000009")
    with pytest.raises(RoboFlow4DError, match="names step-000009, which is not a complete checkpoint"):
        current_state(tmp_path)
    assert current_state(tmp_path / "nothing") is None


def _config():
    return TrainConfig(steps=8, batch_size=2, warmup=1, save_every=3, eval_every=100, log_every=1)


def test_a_run_stopped_mid_way_says_where_it_resumes_and_then_ends_where_an_uninterrupted_run_does(tmp_path,
                                                                                                     capsys):
    for name in "ab":
        (tmp_path / name).mkdir()
    straight = fit(Toy(), DATA, None, tmp_path / "a", _config(), progress=False)
    with pytest.raises(KeyboardInterrupt):
        fit(Toy(stop_at=5), DATA, None, tmp_path / "b", _config(), progress=False)  # stopped in step 5
    assert f"stopped at step 4; a re-run of the same command resumes from step 3 in {tmp_path / 'b/checkpoint'}" \
        in capsys.readouterr().err
    resumed = fit(Toy(), DATA, None, tmp_path / "b", _config(), progress=False)
    assert torch.equal(load_file(str(straight / "model.safetensors"))["weight"],
                       load_file(str(resumed / "model.safetensors"))["weight"])
    steps = [json.loads(line)["step"] for line in (tmp_path / "b/metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 9))


def test_a_save_interval_below_one_step_is_refused():
    with pytest.raises(RoboFlow4DError, match="--save-every"):
        TrainConfig(save_every=0)


def test_a_model_file_cut_short_is_a_one_line_error_naming_it(tmp_path):
    from tiny import TINY

    from roboflow4d.model.roboflow4d import RoboFlow4D

    RoboFlow4D(TINY).save_pretrained(tmp_path / "m")
    weights = tmp_path / "m" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(RoboFlow4DError, match=r"model.safetensors is not a readable safetensors file .*copied only "
                                              "in part"):
        RoboFlow4D.from_pretrained(tmp_path / "m")


def test_outputs_are_checked_before_any_work(tmp_path):
    from roboflow4d.fileio import output_file, output_folder

    (tmp_path / "file").write_text("x")
    with pytest.raises(RoboFlow4DError, match="--out .*file is a file; give a folder"):
        output_folder(tmp_path / "file")
    with pytest.raises(RoboFlow4DError, match="is a folder; give a file name"):
        output_file(tmp_path)
    with pytest.raises(RoboFlow4DError, match="cannot write into .*file/run .*give a folder you can write"):
        output_folder(tmp_path / "file" / "run")  # a folder that cannot be made (as a read-only one cannot)
    assert output_file(tmp_path / "new" / "r.json").parent.is_dir()
