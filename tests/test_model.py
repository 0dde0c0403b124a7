"""The world model on tiny sizes: shapes, diffusion identities, losses, guidance and files."""

import dataclasses
import json

import pytest
import torch
from tiny import TINY, tiny_batch

from roboflow4d.config import override
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model import diffusion
from roboflow4d.model.config import DiffusionConfig, preset
from roboflow4d.model.goal.config import GoalConfig
from roboflow4d.model.roboflow4d import RoboFlow4D


@pytest.fixture
def model():
    torch.manual_seed(0)
    return RoboFlow4D(TINY)


def test_shapes_through_every_module(model):
    batch = tiny_batch()
    cond = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    assert cond.cond.shape == (3, 4 * 32) and cond.memory.shape == (3, 4, 32)
    assert cond.point_embed.shape == (3, 6, 32) and cond.aligned.shape == (3, 8)
    v = model.velocity(torch.randn(3, 6, 5, 3), torch.tensor([0, 5, 99]), cond)
    assert v.shape == (3, 6, 5, 3)
    plans = model.eval().plan(batch["images"][:2], batch["instruction"][:2], num_samples=3)
    assert plans.shape == (2, 3, 6, 5, 3) and torch.isfinite(plans).all()


def test_no_query_points_means_a_zero_point_token(model):
    batch = tiny_batch()
    cond = model.encode(batch["images"], batch["instruction"], None)
    assert torch.count_nonzero(cond.cond[:, 64:96]) == 0 and torch.count_nonzero(cond.point_embed) == 0


def test_v_prediction_matches_the_closed_forms_and_diffusers():
    scheduler = diffusion.training_scheduler(DiffusionConfig())
    x0, noise = torch.randn(4, 6, 5, 3), torch.randn(4, 6, 5, 3)
    t = torch.tensor([0, 10, 50, 99])
    a = scheduler.alphas_cumprod[t].view(-1, 1, 1, 1)
    x_t = scheduler.add_noise(x0, noise, t)
    torch.testing.assert_close(x_t, a.sqrt() * x0 + (1 - a).sqrt() * noise)
    v = scheduler.get_velocity(x0, noise, t)
    torch.testing.assert_close(v, a.sqrt() * noise - (1 - a).sqrt() * x0)
    torch.testing.assert_close(diffusion.predicted_x0(x_t, v, scheduler.alphas_cumprod, t), x0, atol=1e-5, rtol=0)


def test_guidance_with_zero_weight_is_the_conditional_pass(model):
    batch = tiny_batch(b=1)
    model.eval()
    a = model.plan(batch["images"], batch["instruction"], cfg_scale=0.0, generator=torch.Generator().manual_seed(1))
    b = model.plan(batch["images"], batch["instruction"], cfg_scale=1e-12, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)  # w≈0 through the batched (cond, uncond) path
    assert diffusion.guided(torch.ones(2), torch.zeros(2), 0.0).tolist() == [1.0, 1.0]
    assert diffusion.guided(torch.ones(2), torch.zeros(2), 2.0).tolist() == [3.0, 3.0]


def test_visibility_weighting_ignores_fully_occluded_points():
    pred, target = torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 3, 3)
    target[:, 1] = 100.0  # wildly wrong, but occluded
    weight = torch.tensor([[[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]])
    assert diffusion.weighted_v_loss(pred, target, weight).item() == 0.0
    target[:, 0] = 1.0
    assert diffusion.weighted_v_loss(pred, target, weight).item() == pytest.approx(1.0)


@pytest.mark.parametrize("hidden_weight", [0.0, 1.0, 0.25])
def test_hidden_points_weigh_hidden_weight_in_the_diffusion_loss(monkeypatch, hidden_weight):
    config = dataclasses.replace(TINY, diffusion=dataclasses.replace(TINY.diffusion, hidden_weight=hidden_weight))
    torch.manual_seed(0)
    model = RoboFlow4D(config)
    batch = tiny_batch()
    batch["visibility"][:, 0, 2:] = 0.0  # point 0 is hidden from keyframe 2 on
    seen = {}

    original = diffusion.weighted_v_loss

    def spy(v_pred, v_target, weight):
        seen["weight"] = weight
        return original(v_pred, v_target, weight)

    monkeypatch.setattr(diffusion, "weighted_v_loss", spy)
    model.loss(batch, generator=torch.Generator().manual_seed(0))
    expected = torch.ones_like(batch["visibility"])
    expected[:, 0, 2:] = hidden_weight
    torch.testing.assert_close(seen["weight"], expected)


def test_hidden_weight_outside_0_1_is_refused():
    with pytest.raises(RoboFlow4DError, match="hidden_weight must be in"):
        DiffusionConfig(hidden_weight=1.5)


def test_smoothness_loss_is_zero_on_straight_constant_velocity_tracks():
    t = torch.arange(7.0)
    straight = (torch.tensor([0.1, -0.2, 0.05]) * t[:, None] + torch.tensor([1.0, 2.0, 3.0]))[None, None]
    assert diffusion.smoothness_loss(straight, 1e-3).item() == pytest.approx(0.0, abs=1e-6)
    bent = straight.clone()
    bent[..., 3, :] += 0.5
    assert diffusion.smoothness_loss(bent, 1e-3).item() > 0.1


def test_save_load_round_trip_is_bit_exact(model, tmp_path):
    model.set_statistics(torch.tensor([0.1, 0.2, 0.3]), torch.tensor([1.0, 2.0, 3.0]))
    model.save_pretrained(tmp_path)
    loaded = RoboFlow4D.from_pretrained(tmp_path)
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    batch = tiny_batch(b=1)
    plans = [m.eval().plan(batch["images"], batch["instruction"], generator=torch.Generator().manual_seed(3))
             for m in (model, loaded)]
    assert torch.equal(*plans)


def test_a_folder_whose_config_and_tensors_disagree_is_refused(model, tmp_path):
    model.save_pretrained(tmp_path)
    meta = json.loads((tmp_path / "config.json").read_text())
    meta["model"]["depth"] = 3
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(RoboFlow4DError, match=r"does not match config.json \(missing: dit.blocks.2"):
        RoboFlow4D.from_pretrained(tmp_path)
    with pytest.raises(RoboFlow4DError, match="is not a RoboFlow4D model folder: config.json is missing"):
        RoboFlow4D.from_pretrained(tmp_path / "nothing")


def test_training_drives_the_loss_down_on_a_handful_of_samples():
    torch.manual_seed(0)
    config = dataclasses.replace(TINY, point_drop_prob=0.0, diffusion=DiffusionConfig(p_uncond=0.0))
    model = RoboFlow4D(config)
    batch = tiny_batch(b=4, config=config)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)

    def loss_at(seed):  # the same noise and timesteps every time
        return model.loss(batch, generator=torch.Generator().manual_seed(seed))["diff"]

    before = loss_at(0).item()
    for _ in range(200):
        opt.zero_grad()
        loss_at(0).backward()
        opt.step()
    assert loss_at(0).item() < 0.05 * before


def test_paper_preset_encoders_have_the_published_sizes(capsys):
    from roboflow4d.cli import main

    assert main(["info", "--preset", "paper"]) == 0
    out = capsys.readouterr().out
    rows = {line[:34].strip(): float(line[34:].split()[0]) for line in out.splitlines() if line.endswith(" M")}
    assert rows["DINOv2 (local patch tokens)"] == pytest.approx(86.6, rel=0.02)  # dinov2-base
    assert rows["SigLIP (global image + text)"] == pytest.approx(203.2, rel=0.01)  # siglip-base-patch16-224
    assert rows["FlowDiT: adaLN modulators"] == pytest.approx(236.0, rel=0.03)  # the release's 10 modulators
    assert rows["total"] == pytest.approx(sum(v for k, v in rows.items() if k != "total"), abs=0.05)
    # the paper's 0.76B is 759.6 M in the authors' release; this preset is 732.6 M (its text tower and patch
    # size differ, docs/results/flow_model_architecture.md): pinned, so a change of architecture shows
    assert rows["total"] == pytest.approx(732.58, abs=0.01)
    assert "this preset -3.6%" in out


def test_info_counts_the_options_set(capsys):
    from roboflow4d.cli import main

    options = ["goal={}", "goal.keypoints=4"]
    assert main(["info", *(x for o in options for x in ("--set", o))]) == 0
    out = capsys.readouterr().out
    assert out.startswith("preset cpu-tiny --set goal={} --set goal.keypoints=4")
    rows = {line[:34].strip(): float(line[34:].split()[0]) for line in out.splitlines() if line.endswith(" M")}
    model = RoboFlow4D(override(preset("cpu-tiny"), options))
    assert model.config.goal.keypoints == 4
    assert rows["goal: pointer"] == pytest.approx(
        sum(p.numel() for p in model.goal.pointer.parameters()) / 1e6, abs=0.005)
    assert rows["total"] == pytest.approx(sum(p.numel() for p in model.parameters()) / 1e6, abs=0.01)
    assert main(["info", "--set", "no_such=1"]) == 2
    assert "no such option" in capsys.readouterr().err
    assert main(["info", "--set", "goal.keypoints=4"]) == 2
    assert "'goal' is off (null): turn it on first with --set goal={}" in capsys.readouterr().err


def test_fourier_features_keep_the_coordinates_and_add_two_per_band():
    from roboflow4d.model.layers import fourier_features

    x = torch.tensor([[0.5, -0.25]])
    f = fourier_features(x, 3)
    assert f.shape == (1, 2 * (1 + 2 * 3))
    torch.testing.assert_close(f[0, :2], x[0])
    scaled = torch.pi * torch.tensor([1.0, 2.0, 4.0])[None] * x[0, :, None]  # (coordinate, band)
    torch.testing.assert_close(f[0, 2:8], torch.sin(scaled).flatten())
    torch.testing.assert_close(f[0, 8:], torch.cos(scaled).flatten())
    assert fourier_features(x, 0) is x


def test_point_features_are_the_patch_feature_under_each_point():
    from roboflow4d.model.encoders import PointEncoder

    torch.manual_seed(0)
    enc = PointEncoder(TINY)
    fmap = torch.randn(1, TINY.dim, 4, 4)  # a 4x4 patch grid over a 32x32 image: patches of 8 px
    uv = torch.tensor([[[4.0, 4.0], [8.0 * 2 + 4, 8.0 * 3 + 4]]])  # the centres of patches (0, 0) and (3, 2)
    has = torch.ones(1, dtype=torch.bool)
    _, with_map = enc(uv, (32, 32), has, fmap)
    _, without = enc(uv, (32, 32), has, torch.zeros_like(fmap))
    expected = enc.feature_proj(torch.stack([fmap[0, :, 0, 0], fmap[0, :, 3, 2]])) - enc.feature_proj.bias
    torch.testing.assert_close(with_map[0] - without[0], expected)
    _, none = enc(uv, (32, 32), torch.zeros(1, dtype=torch.bool), fmap)
    assert torch.count_nonzero(none) == 0


def test_point_crops_are_the_pixels_around_each_point_at_the_input_resolution():
    from roboflow4d.model.encoders import point_crops

    frame = torch.arange(3 * 6 * 8, dtype=torch.float32).reshape(1, 3, 6, 8) / 1000  # (B, 3, H=6, W=8)
    uv = torch.tensor([[[2.5, 3.5], [0.5, 0.5]]])  # pixel centres of (row 3, col 2) and (row 0, col 0)
    crops = point_crops(frame, uv, 3).view(1, 2, 3, 3, 3)  # (B, m, channel, dy, dx)
    torch.testing.assert_close(crops[0, 0], frame[0, :, 2:5, 1:4] - 0.5)
    torch.testing.assert_close(crops[0, 1, :, 1:, 1:], frame[0, :, 0:2, 0:2] - 0.5)
    outside = torch.cat([crops[0, 1, :, 0].flatten(), crops[0, 1, :, :, 0].flatten()])  # above and left of it
    torch.testing.assert_close(outside, torch.zeros_like(outside), rtol=0, atol=1e-6)


def test_point_crop_feeds_the_point_tokens_and_round_trips(tmp_path):
    torch.manual_seed(0)
    model = RoboFlow4D(dataclasses.replace(TINY, point_crop=5)).eval()
    batch = tiny_batch()
    cond = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    other = batch["images"].clone()
    u, v = batch["query_uv"][0, 0].long().tolist()
    other[0, -1, :, v, u] += 0.5  # one pixel under the first point of the first sample, in the start frame
    changed = model.encode(other, batch["instruction"], batch["query_uv"]).point_embed
    assert not torch.allclose(changed[0, 0], cond.point_embed[0, 0])
    model.save_pretrained(tmp_path / "m")
    again = RoboFlow4D.from_pretrained(tmp_path / "m")
    assert again.config.point_crop == 5
    torch.testing.assert_close(again.encode(batch["images"], batch["instruction"], batch["query_uv"]).point_embed,
                               cond.point_embed, rtol=0, atol=0)


def test_training_timesteps_start_at_train_t_min(model, monkeypatch):
    config = TINY.replace(diffusion=DiffusionConfig(train_t_min=0.9))
    high = RoboFlow4D(config)
    drawn = []
    for m in (model, high):
        add_noise = m._noise_scheduler.add_noise
        monkeypatch.setattr(m._noise_scheduler, "add_noise",
                            lambda x0, noise, t, add_noise=add_noise: drawn.append(t) or add_noise(x0, noise, t))
        for seed in range(20):
            m.loss(tiny_batch(b=8), generator=torch.Generator().manual_seed(seed))
    uniform, skewed = torch.cat(drawn[:20]), torch.cat(drawn[20:])
    assert uniform.min() < 90 and skewed.min() >= 90 and skewed.max() <= 99
    with pytest.raises(RoboFlow4DError, match=r"train_t_min must be in \[0, 1\)"):
        DiffusionConfig(train_t_min=1.0)
    batch = tiny_batch(b=1)  # sampling must stay where the model was trained: 1 trailing step starts at t = 99
    assert high.eval().plan(batch["images"], batch["instruction"], steps=1).shape == (1, 1, 6, 5, 3)
    with pytest.raises(RoboFlow4DError, match="trained on timesteps >= 90 only.*use --steps 1"):
        high.plan(batch["images"], batch["instruction"], steps=4)


def test_train_points_trains_on_a_fresh_subset_and_the_goal_on_all_points(monkeypatch):
    config = TINY.replace(train_points=3, goal=GoalConfig(keypoints=2))
    torch.manual_seed(0)
    model = RoboFlow4D(config)
    model.set_camera(torch.eye(3), torch.eye(3, 4) + torch.tensor([0.0, 0.0, 0.0, 1.0]), torch.full((2,), 0.5))
    batch = tiny_batch(b=4)
    codes = torch.arange(1, 7) / 10  # each point's visibility tells which points the diffusion loss saw
    batch["visibility"] = codes.view(1, 6, 1).expand(4, 6, 5).clone()
    seen, goals = [], []
    original = diffusion.weighted_v_loss
    monkeypatch.setattr(diffusion, "weighted_v_loss",
                        lambda v_pred, v_target, weight: seen.append(weight) or original(v_pred, v_target, weight))
    model.goal.pointer.register_forward_hook(lambda module, args, out: goals.append(out.goal))
    losses = [model.loss(batch, generator=torch.Generator().manual_seed(s)) for s in range(2)]
    kept = [torch.round(w[:, :, 0] * 10).long() - 1 for w in seen]  # (B, 3) point indices
    for index in kept:
        assert index.shape == (4, 3)
        assert all(len(set(row.tolist())) == 3 and row.tolist() == sorted(row.tolist()) for row in index)
    assert not torch.equal(kept[0], kept[1])  # drawn anew every step
    centroid = model.normalise(batch["flow"])[:, :, -1].mean(1)  # of all six points
    expected = (goals[0] - centroid).square().sum(-1).mean()
    torch.testing.assert_close(losses[0]["goal"], expected)


def test_train_points_of_zero_or_n_keep_every_point_and_draw_nothing_more():
    batch = tiny_batch()
    losses = []
    for keep in (0, 6):
        torch.manual_seed(0)
        model = RoboFlow4D(TINY.replace(train_points=keep))
        losses.append(model.loss(batch, generator=torch.Generator().manual_seed(0)))
    assert losses[0].keys() == losses[1].keys()
    for name in losses[0]:
        assert torch.equal(losses[0][name], losses[1][name])
    with pytest.raises(RoboFlow4DError, match=r"train_points must be >= 0"):
        TINY.replace(train_points=-1)


def test_plan_checks_its_inputs_at_the_boundary(tmp_path):
    import json

    from PIL import Image

    from roboflow4d.model.planning import plan_from_files

    model = RoboFlow4D(TINY)
    model.save_pretrained(tmp_path / "m")
    square, wide = tmp_path / "square.png", tmp_path / "wide.png"
    Image.new("RGB", (48, 48), (90, 90, 90)).save(square)
    Image.new("RGB", (64, 48), (90, 90, 90)).save(wide)
    points = tmp_path / "uv.json"
    points.write_text(json.dumps([[10, 10]] * (TINY.num_points - 1) + [[48, 5]]))
    short = "push the cube"
    result = plan_from_files(tmp_path / "m", square, short)
    assert result["warnings"] == [] and result["shape"] == [1, TINY.num_points, TINY.num_keyframes, 3]
    with pytest.raises(RoboFlow4DError, match="the instruction is empty"):
        plan_from_files(tmp_path / "m", square, "  ")
    with pytest.raises(RoboFlow4DError, match="wide.png is 64x48: the model was trained on square camera images"):
        plan_from_files(tmp_path / "m", wide, short)
    with pytest.raises(RoboFlow4DError, match=r"point 5 \(48, 5\) and 0 more lie outside the 48x48 image"):
        plan_from_files(tmp_path / "m", square, short, points=points)
    long = "pick up the red cube and stack it on the green cube"
    [warning] = plan_from_files(tmp_path / "m", square, long)["warnings"]
    assert f"reads at most {TINY.text_max_length} tokens" in warning
    assert f"it reads {long[:TINY.text_max_length - 1]!r}" in warning
    # a model trained on that very instruction learned from the same cut: nothing to warn of
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    (tmp_path / "m" / "config.json").write_text(json.dumps({**config, "trained_on": {"instructions": [long]}}))
    assert plan_from_files(tmp_path / "m", square, long)["warnings"] == []
    # where the plan goes is checked before the model is even loaded
    with pytest.raises(RoboFlow4DError, match="is a folder; give a file name"):
        plan_from_files(tmp_path / "missing-model", square, short, out=tmp_path)
    with pytest.raises(RoboFlow4DError, match="lies under .*square.png, which is a file"):
        plan_from_files(tmp_path / "missing-model", square, short, out=square / "plan.json")


def test_a_cut_instruction_is_reported_once_per_model_by_the_loop_and_the_service(tmp_path, capsys):
    import numpy as np

    from roboflow4d.model.plan_request import LocalPlanner, PlanRequest

    planner = LocalPlanner(RoboFlow4D(TINY).eval())
    frames = np.zeros((TINY.history, 48, 48, 3), np.uint8)
    long = "pick up the red cube and stack it on the green cube"
    for _ in range(3):  # an episode asks with one instruction plan after plan
        planner.plan(PlanRequest(frames, long, None, seed=0))
    planner.plan(PlanRequest(frames, "push the cube", None, seed=0))
    warnings = capsys.readouterr().err.strip().splitlines()
    assert len(warnings) == 1 and f"it reads {long[:TINY.text_max_length - 1]!r}" in warnings[0]


def test_training_says_which_instructions_its_text_encoder_reads_in_part():
    from roboflow4d.model.encoders import byte_readable, report_cut

    lines = []
    texts = ["push the cube to the goal region", "pick up the cube and move it to the goal position", "lift"]
    report_cut(texts, lambda text: byte_readable(text, 32), "world model", log=lines.append)
    assert lines == ["note: the world model's text encoder reads 2 of 3 instructions in part, told apart still "
                     "(e.g. 'pick up the cube and move it to the goal position' as 'pick up the cube and move it to"
                     "'); --set text_max_length=50 reads them whole"]
    report_cut(texts, lambda text: byte_readable(text, 64), "world model", log=lines.append)
    assert len(lines) == 1  # nothing cut, nothing said
