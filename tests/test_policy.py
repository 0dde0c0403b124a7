"""The action policies on tiny sizes: shapes, the flow encoder, plan handling, normalisation and files."""

from pathlib import Path

import pytest
import torch
from tiny import TINY_POLICY, policy_obs, policy_plan

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.policy.encoders import FlowEncoder
from roboflow4d.policy.policy import FlowPolicy, RangeNormaliser


def _policy(denoiser, use_flow, seed=0):
    torch.manual_seed(seed)
    return FlowPolicy(TINY_POLICY.replace(denoiser=denoiser, use_flow=use_flow)).eval()


@pytest.mark.parametrize("denoiser", ["dp", "dit"])
@pytest.mark.parametrize("use_flow", [False, True])
def test_both_denoisers_give_chunks_of_the_configured_shape(denoiser, use_flow):
    policy = _policy(denoiser, use_flow)
    plan = policy_plan() if use_flow else None
    chunk = policy.predict(**{"images": policy_obs()["images"], "state": policy_obs()["state"]}, plan=plan,
                           generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (2, 8, 3) and torch.isfinite(chunk).all()
    executed = policy.act(policy_obs(), plan, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(executed, chunk[:, :4])


def test_the_flow_encoder_does_not_depend_on_the_order_of_the_points():
    torch.manual_seed(0)
    encoder = FlowEncoder(TINY_POLICY)
    plan, has = policy_plan(), torch.ones(2, dtype=torch.bool)
    shuffled = plan[:, torch.randperm(TINY_POLICY.num_points)]
    torch.testing.assert_close(encoder(plan, has), encoder(shuffled, has), atol=1e-6, rtol=1e-5)
    keyframes_reversed = plan.flip(2)  # keyframe order is information: it must change the feature
    assert not torch.allclose(encoder(plan, has), encoder(keyframes_reversed, has), atol=1e-4)
    no_plan = encoder(plan, torch.zeros(2, dtype=torch.bool))
    torch.testing.assert_close(no_plan, encoder.no_plan.expand(2, -1))


def test_a_base_policy_refuses_a_plan_and_a_flow_policy_needs_one_unless_told_to_fall_back():
    base, flow = _policy("dp", False), _policy("dp", True)
    with pytest.raises(RoboFlow4DError, match="trained without flow plans"):
        base.act(policy_obs(), policy_plan())
    with pytest.raises(RoboFlow4DError, match="allow_no_plan=True"):
        flow.act(policy_obs())
    fallback = flow.act(policy_obs(), allow_no_plan=True, generator=torch.Generator().manual_seed(0))
    planned = flow.act(policy_obs(), policy_plan(), generator=torch.Generator().manual_seed(0))
    assert fallback.shape == planned.shape == (2, 4, 3)


def test_range_normalisation_round_trips_and_maps_the_range_onto_minus_one_one():
    norm = RangeNormaliser(3)
    low, high = torch.tensor([-2.0, 0.0, 5.0]), torch.tensor([2.0, 1.0, 5.0])  # the last one is constant
    norm.fit(low, high)
    x = torch.tensor([[-2.0, 0.0, 5.0], [2.0, 1.0, 5.0], [0.5, 0.25, 5.0]])
    y = norm.normalise(x)
    torch.testing.assert_close(y[0, :2], torch.tensor([-1.0, -1.0]))
    torch.testing.assert_close(y[1, :2], torch.tensor([1.0, 1.0]))
    assert y[:, 2].abs().max() == 0
    torch.testing.assert_close(norm.denormalise(y), x)


@pytest.mark.parametrize("denoiser", ["dp", "dit"])
def test_save_and_load_give_the_same_actions_bit_for_bit(denoiser, tmp_path):
    policy = _policy(denoiser, True)
    policy.set_statistics((torch.full((3,), -2.0), torch.full((3,), 3.0)),
                          (torch.full((5,), -1.0), torch.full((5,), 1.0)), torch.ones(3), torch.full((3,), 2.0))
    policy.save_pretrained(tmp_path)
    loaded = FlowPolicy.from_pretrained(tmp_path)
    assert loaded.config == policy.config
    a = policy.act(policy_obs(), policy_plan(), generator=torch.Generator().manual_seed(3))
    b = loaded.act(policy_obs(), policy_plan(), generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_a_folder_with_weights_of_another_config_is_refused(tmp_path):
    _policy("dp", False).save_pretrained(tmp_path)
    _policy("dit", False).save_pretrained(tmp_path / "other")
    (tmp_path / "policy.safetensors").write_bytes((tmp_path / "other/policy.safetensors").read_bytes())
    with pytest.raises(RoboFlow4DError, match="does not match policy_config.json"):
        FlowPolicy.from_pretrained(tmp_path)


@pytest.mark.parametrize("denoiser", ["dp", "dit"])
def test_training_overfits_a_few_chunks(denoiser):
    torch.manual_seed(0)
    policy = FlowPolicy(TINY_POLICY.replace(denoiser=denoiser, use_flow=True, plan_drop_prob=0.0))
    g = torch.Generator().manual_seed(0)
    batch = {**policy_obs(4), "actions": torch.rand(4, 8, 3, generator=g) * 2 - 1, "plan": policy_plan(4),
             "has_plan": torch.ones(4, dtype=torch.bool)}
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    fixed = torch.Generator().manual_seed(1)

    def loss_at(seed):
        return policy.loss(batch, generator=fixed.manual_seed(seed))["total"]

    before = loss_at(0).item()
    for step in range(300):
        opt.zero_grad()
        loss_at(step % 8).backward()
        opt.step()
    assert loss_at(0).item() < 0.1 * before


def test_resnet18_views_load_local_pretrained_weights_with_groupnorm(tmp_path):
    from transformers import ResNetConfig, ResNetModel

    torch.manual_seed(0)
    tiny = ResNetModel(ResNetConfig(embedding_size=8, hidden_sizes=[8, 16], depths=[1, 1], layer_type="basic"))
    tiny.save_pretrained(tmp_path / "resnet")
    policy = FlowPolicy(TINY_POLICY.replace(vision="resnet18", vision_weights=str(tmp_path / "resnet")))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in policy.modules())
    conv = policy.image.backbone.embedder.embedder.convolution.weight
    torch.testing.assert_close(conv, tiny.embedder.embedder.convolution.weight)  # the saved weights, not random
    a = policy.eval().predict(**policy_obs(), generator=torch.Generator().manual_seed(0))
    assert a.shape == (2, 8, 3)
    policy.save_pretrained(tmp_path / "policy")
    (tmp_path / "resnet/model.safetensors").unlink()  # a saved policy needs nothing but its own folder
    loaded = FlowPolicy.from_pretrained(tmp_path / "policy")
    b = loaded.predict(**policy_obs(), generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)


def test_set_sampling_moves_the_steps_and_rejects_an_unknown_spacing():
    policy = _policy("dp", False)
    policy.set_sampling(steps=2, spacing="trailing")
    policy._sampler.set_timesteps(policy.config.diffusion.sample_steps)
    t = TINY_POLICY.diffusion.train_timesteps
    assert policy._sampler.timesteps.tolist() == [t - 1, t // 2 - 1]  # trailing: step one starts from pure noise
    policy.set_sampling(spacing="leading")
    policy._sampler.set_timesteps(policy.config.diffusion.sample_steps)
    assert policy._sampler.timesteps.tolist() == [t // 2, 0]
    with pytest.raises(RoboFlow4DError, match="timestep_spacing must be leading or trailing"):
        policy.set_sampling(spacing="middle")
    chunk = policy.act(policy_obs(), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (2, TINY_POLICY.action_horizon, TINY_POLICY.action_dim) and torch.isfinite(chunk).all()


def test_goal_offsets_move_the_goal_keyframe_at_most_the_length_and_the_first_not():
    from roboflow4d.policy.policy import random_goal_offsets

    plans = torch.zeros(64, 5, 10, 3)
    offsets = random_goal_offsets(plans, 0.04, torch.Generator().manual_seed(0))
    assert offsets.shape == (64, 1, 10, 3)
    goal = offsets[:, 0, -1].norm(dim=-1)
    assert (goal <= 0.04 + 1e-6).all() and goal.max() > 0.03 and goal.min() < 0.01  # lengths spread over [0, r]
    assert torch.equal(offsets[:, 0, 0], torch.zeros(64, 3))
    torch.testing.assert_close(offsets[:, 0, 5].norm(dim=-1), goal * 5 / 9)  # keyframes between in proportion
    mean_direction = (offsets[:, 0, -1] / goal[:, None]).mean(0)
    assert mean_direction.norm() < 0.35  # no preferred direction (64 draws)


def test_the_goal_offset_is_drawn_only_when_asked_so_default_training_is_unchanged():
    config = TINY_POLICY.replace(use_flow=True)
    torch.manual_seed(0)
    policy = FlowPolicy(config)
    obs = policy_obs(config=config)
    batch = {**obs, "actions": torch.rand(2, config.pred_horizon, config.action_dim),
             "plan": policy_plan(config=config)}
    plain = policy.loss(batch, torch.Generator().manual_seed(1))["total"]
    again = policy.loss(batch, torch.Generator().manual_seed(1))["total"]
    policy.config = config.replace(plan_goal_offset=0.05)
    moved = policy.loss(batch, torch.Generator().manual_seed(1))["total"]
    assert torch.equal(plain, again) and not torch.equal(plain, moved)
    with pytest.raises(RoboFlow4DError, match="plan_goal_offset and flow_noise_std are metres >= 0"):
        config.replace(plan_goal_offset=-0.01)


def test_two_demo_folders_of_one_name_are_refused(tmp_path):
    from roboflow4d.policy.train import demo_folders

    assert demo_folders("a/demos") == [Path("a/demos")]
    with pytest.raises(RoboFlow4DError, match="two demo folders are named 'demos'"):
        demo_folders([tmp_path / "a" / "demos", tmp_path / "b" / "demos"])


def test_a_wrist_camera_policy_reads_the_wrist_view_through_its_own_encoder_and_refuses_acting_without_it(tmp_path):
    torch.manual_seed(0)
    config = TINY_POLICY.replace(wrist_camera=True)
    policy = FlowPolicy(config).eval()
    assert policy.cond_dim == FlowPolicy(TINY_POLICY).cond_dim + config.obs_horizon * config.vision_dim
    obs = policy_obs()
    with pytest.raises(RoboFlow4DError, match="reads the wrist camera too: pass wrist_images"):
        policy.act(obs)
    wrist = torch.rand(obs["images"].shape, generator=torch.Generator().manual_seed(3))
    cond = policy.condition(obs["images"], obs["state"], wrist_images=wrist)
    assert not torch.allclose(cond, policy.condition(obs["images"], obs["state"], wrist_images=wrist.flip(-1)))
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    chunk = policy.act({**obs, "wrist_images": wrist}, generator=g())
    policy.save_pretrained(tmp_path / "p")
    again = FlowPolicy.from_pretrained(tmp_path / "p")
    assert torch.equal(again.act({**obs, "wrist_images": wrist}, generator=g()), chunk)


def test_the_loops_executor_gives_a_language_policy_its_tasks_instruction():
    import numpy as np

    from roboflow4d.loop.adapters import PolicyExecutor

    torch.manual_seed(0)
    policy = FlowPolicy(TINY_POLICY.replace(use_language=True, state_dim=16)).eval()
    rng = np.random.default_rng(0)
    frame = {"rgb": rng.integers(0, 255, (40, 40, 3), dtype=np.uint8), "qpos": rng.normal(size=9),
             "tcp_pose": rng.normal(size=7)}
    chunks = {}
    for text in ("put the soup in the basket", "put the milk in the basket"):
        chunks[text] = PolicyExecutor(policy, instruction=text, seed=0).act([frame], None)
    a, b = chunks.values()
    assert not np.allclose(a, b)  # before, every instruction reached the policy as ""
    wrist = PolicyExecutor(FlowPolicy(TINY_POLICY.replace(wrist_camera=True, state_dim=16)).eval())
    with pytest.raises(RoboFlow4DError, match="reads the wrist camera, the environment's frames have no 'wrist_rgb'"):
        wrist.act([frame], None)
