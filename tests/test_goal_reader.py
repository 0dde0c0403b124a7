"""The goal reader: the goal's pixel as a target, the cross-entropy to it, and a model that reads its goal so."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from test_flow_space import _camera
from test_keypoints import GOAL_TINY, _model_with_camera
from test_model import _batch

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.config import DiffusionConfig
from roboflow4d.model.encoders import point_crops, resize_images
from roboflow4d.model.flow_space import project_to_image
from roboflow4d.model.goal_losses import goal_view_losses
from roboflow4d.model.goal_reader import peak_pixel, pixel_loss, pixel_target
from roboflow4d.model.keypoints import COORD_BOUND, HEIGHT_SCALE, expected_pixel, lift_to_plane
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.model.summary import parameter_table

READER_TINY = GOAL_TINY.replace(goal_reader=True, keypoint_glimpse=5,
                                diffusion=dataclasses.replace(GOAL_TINY.diffusion, lambda_goal_pixel=0.1))


def test_projecting_a_lifted_pixel_gives_the_pixel_back():
    uv = torch.tensor([[[0.3, 0.6]], [[0.55, 0.45]]])
    points = lift_to_plane(uv, *_camera(2), plane_z=torch.tensor([[0.02], [0.2]]))
    torch.testing.assert_close(project_to_image(points[:, 0], *_camera(2))[0], uv[:, 0], atol=1e-6, rtol=0)


def test_a_pixels_target_sums_to_one_over_four_cells_and_its_expected_pixel_is_the_pixel():
    uv = torch.tensor([[0.3, 0.6], [0.51, 0.07], [0.5 / 16, 0.5 / 8]])  # the last on a cell's centre
    target = pixel_target(uv, 8, 16)
    torch.testing.assert_close(target.sum(-1), torch.ones(3))
    assert ((target > 0).sum(-1) <= 4).all() and (target[2] > 0).sum() == 1
    torch.testing.assert_close(expected_pixel(target.view(3, 1, 8, 16))[:, 0], uv, atol=1e-6, rtol=0)
    # beyond the outer cells' centres: on them, still one in all
    outside = pixel_target(torch.tensor([[-0.2, 1.3]]), 8, 16)
    assert outside.sum() == pytest.approx(1.0) and outside.view(8, 16)[7, 0] == pytest.approx(1.0)


def test_the_pixel_loss_is_least_for_the_map_that_is_the_target_and_then_its_entropy():
    uv = torch.tensor([[0.3, 0.6]])
    target = pixel_target(uv, 8, 16)
    exact = target.clamp_min(1e-12).log().view(1, 8, 16)
    entropy = -(target * target.clamp_min(1e-12).log()).sum(-1)
    torch.testing.assert_close(pixel_loss(exact, uv), entropy)
    flat = torch.full((1, 8, 16), -torch.log(torch.tensor(128.0)))
    elsewhere = torch.log_softmax(torch.zeros(1, 128).index_fill(1, torch.tensor([5]), 20.0), -1).view(1, 8, 16)
    assert pixel_loss(exact, uv) < pixel_loss(flat, uv) < pixel_loss(elsewhere, uv)


def test_the_goal_reader_is_checked():
    with pytest.raises(RoboFlow4DError, match="goal_reader .* needs goal_from_keypoints=true and keypoint_glimpse"):
        GOAL_TINY.replace(goal_reader=True)  # no glimpse
    with pytest.raises(RoboFlow4DError, match="goal_reader .* needs goal_from_keypoints=true"):
        GOAL_TINY.replace(goal_from_keypoints=False, goal_reader=True, keypoint_glimpse=5)
    with pytest.raises(RoboFlow4DError, match="diffusion.goal_spread acts on the pointer"):
        READER_TINY.replace(diffusion=dataclasses.replace(READER_TINY.diffusion, goal_spread=1.0))
    with pytest.raises(RoboFlow4DError, match="lambda_goal_pixel must be >= 0"):
        DiffusionConfig(lambda_goal_pixel=-1.0)


def _bounded(model: RoboFlow4D, point: torch.Tensor) -> torch.Tensor:
    """A world point (B, 3) as a reader gives it: normalised, softly bounded, back in metres."""
    normalised = (point - model.position_mean) / model.position_std
    return model.denormalise(COORD_BOUND * torch.tanh(normalised / COORD_BOUND))


def test_the_reader_lifts_its_expected_pixel_to_the_height_its_glimpse_reads(tmp_path):
    model = _model_with_camera(READER_TINY)
    assert model.keypoint_goal is None
    batch = _batch()
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    assert condition.goal_log_weights.shape == (3, 16, 16) and condition.goal_candidates is None
    assert condition.memory.shape == (3, 4 + 16 + 3 + 1, 32)  # + the goal's token
    torch.testing.assert_close(condition.goal_log_weights.exp().sum((1, 2)), torch.ones(3))
    # a new reader: its height starts at zero, so the goal is its expected pixel lifted to the plane
    uv = expected_pixel(condition.goal_log_weights.exp()[:, None])
    start_camera = model.start_camera(3, (48, 48), None, uv)
    on_plane = lift_to_plane(uv, *start_camera, plane_z=READER_TINY.keypoint_plane_z)[:, 0]
    torch.testing.assert_close(model.read_goal(batch["images"], batch["instruction"], batch["query_uv"]),
                               _bounded(model, on_plane), atol=1e-5, rtol=0)
    # a height read from the glimpse lifts the goal along the same ray
    with torch.no_grad():
        model.goal_reader.height[-1].bias.fill_(0.5)
    lifted = model.read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    higher = lift_to_plane(uv, *start_camera, plane_z=READER_TINY.keypoint_plane_z + 0.5 * HEIGHT_SCALE)[:, 0]
    torch.testing.assert_close(lifted, _bounded(model, higher), atol=1e-5, rtol=0)
    assert (lifted[:, 2] - _bounded(model, on_plane)[:, 2] > 0.02).all()
    # rebuilt exactly, and counted
    model.eval().save_pretrained(tmp_path / "m")
    again = RoboFlow4D.from_pretrained(tmp_path / "m").read_goal(batch["images"], batch["instruction"],
                                                                  batch["query_uv"])
    torch.testing.assert_close(again, lifted, atol=0, rtol=0)
    assert ("goal reader", sum(p.numel() for p in model.goal_reader.parameters())) in parameter_table(model)


def test_the_readers_map_follows_the_condition_once_its_modulation_is_trained():
    model = _model_with_camera(READER_TINY).eval()
    features = torch.randn(2, 32, 16, 16)
    frame, camera = torch.rand(2, 3, 32, 32), _camera(2)
    stats = model.position_mean, model.position_std
    contexts = torch.randn(2, 3 * READER_TINY.dim)
    same = torch.stack([features[0], features[0]])
    reading = model.goal_reader(same, frame[[0, 0]], *camera, contexts, *stats)
    torch.testing.assert_close(reading.log_weights[0], reading.log_weights[1])  # zero modulation at first
    torch.nn.init.normal_(model.goal_reader.film.weight, std=0.5)
    reading = model.goal_reader(same, frame[[0, 0]], *camera, contexts, *stats)
    assert (reading.log_weights[0] - reading.log_weights[1]).abs().max() > 1e-2
    # a given goal changes what the FlowDiT is told, not the reading
    given = model.goal_reader(same, frame[[0, 0]], *camera, contexts, *stats, torch.full((2, 3), 0.3))
    torch.testing.assert_close(given.goal, reading.goal)
    assert (given.embed - reading.embed).abs().max() > 1e-3
    assert reading.goal.abs().max() <= COORD_BOUND


def test_with_several_maps_the_condition_only_chooses_among_maps_of_the_frame():
    model = _model_with_camera(READER_TINY.replace(goal_reader_maps=2)).eval()
    reader = model.goal_reader
    assert reader.film is None
    features, contexts = torch.randn(2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    same = torch.stack([features[0], features[0]])
    with torch.no_grad():
        maps = torch.log_softmax(reader.to_map(reader.conv(same)).flatten(2), dim=-1)  # (2, 2, 256)
        mixed = reader.map_log_weights(same, contexts)
        torch.testing.assert_close(mixed.exp().sum(-1), torch.ones(2))
        torch.testing.assert_close(mixed, (0.5 * maps.exp()).sum(1).log())  # no choice yet: an even mixture
        # a condition that chooses map 0 for the first context and map 1 for the second
        reader.choose.weight.zero_()
        reader.choose.weight[0] = 50.0 * contexts[0] / contexts[0].norm()
        reader.choose.weight[1] = 50.0 * contexts[1] / contexts[1].norm()
        chosen = reader.map_log_weights(same, contexts)
    choice = torch.softmax(reader.choose(contexts), -1).detach()
    assert choice[0, 0] > 0.999 and choice[1, 1] > 0.999
    torch.testing.assert_close(chosen[0], maps[0, 0], atol=1e-2, rtol=0)  # the frame's own maps, as they are
    torch.testing.assert_close(chosen[1], maps[1, 1], atol=1e-2, rtol=0)
    reading = reader(same, torch.rand(2, 3, 32, 32), *_camera(2), contexts, model.position_mean, model.position_std)
    torch.testing.assert_close(reading.log_weights.flatten(1), chosen)
    with pytest.raises(RoboFlow4DError, match="goal_reader_maps must be >= 0"):
        READER_TINY.replace(goal_reader_maps=-1)
    with pytest.raises(RoboFlow4DError, match="goal_reader_maps must be >= 0 .* needs goal_reader=true"):
        GOAL_TINY.replace(goal_reader_maps=2)


def test_the_pixel_loss_trains_the_readers_map_and_the_goal_loss_its_height():
    model = _model_with_camera(READER_TINY).train()
    batch = _batch()
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    target = (batch["flow"][:, :, -1].mean(1) - model.position_mean) / model.position_std
    camera = model.start_camera(3, (48, 48), None, target)
    uv, _ = project_to_image(model.denormalise(target), *camera)
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    torch.testing.assert_close(losses["goal_pixel"], pixel_loss(condition.goal_log_weights, uv).mean())
    expected = losses["diff"] + 1e-3 * losses["smooth"] + 0.5 * losses["align"] + 0.5 * losses["goal"] + \
        0.1 * losses["goal_pixel"]
    torch.testing.assert_close(losses["total"], expected)
    losses["goal_pixel"].backward(retain_graph=True)
    assert model.goal_reader.to_map[-1].weight.grad.abs().sum() > 0
    assert model.keypoints.net[0].weight.grad.abs().sum() > 0  # the keypoint net's features learn it too
    assert model.goal_reader.height[0].weight.grad is None  # the map's loss does not reach the height
    model.zero_grad()
    losses["goal"].backward()
    assert model.goal_reader.height[-1].weight.grad.abs().sum() > 0


@pytest.mark.parametrize("maps", [0, 2])
def test_a_reader_trained_on_one_scene_finds_its_goals_pixel(maps):
    torch.manual_seed(0)
    model = _model_with_camera(READER_TINY.replace(goal_reader_maps=maps)).train()
    batch = _batch(b=2)
    batch["images"][:] = 0.2
    goal = torch.tensor([0.05, -0.04, 0.08])  # metres, world; its pixel is where the scene is bright
    camera = model.start_camera(2, (48, 48), None, goal)
    exact = project_to_image(goal.expand(2, 3), *camera)[0][0] * 48
    u, v = exact.floor().long().tolist()
    batch["images"][:, :, :, v - 2:v + 3, u - 2:u + 3] = 1.0
    batch["flow"] = goal.expand(2, 6, 5, 3).clone() + torch.randn(2, 6, 5, 3) * 1e-3
    parameters = [*model.goal_reader.parameters(), *model.keypoints.parameters()]
    optimiser = torch.optim.Adam(parameters, lr=1e-2)
    for step in range(60):
        optimiser.zero_grad()
        loss = model.loss(batch, torch.Generator().manual_seed(step))
        (loss["goal_pixel"] + loss["goal"]).backward()
        optimiser.step()
    read = model.eval().read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    pixel = project_to_image(read, *camera)[0] * 48
    assert (pixel - exact).abs().max() < 1.0, (pixel, exact)
    assert (read - goal).norm(dim=-1).max() < 0.03, read


@pytest.mark.parametrize("maps", [0, 2])
def test_a_reader_of_two_frames_spreads_one_map_over_both_and_two_equal_frames_read_as_one(maps):
    model = _model_with_camera(READER_TINY.replace(goal_reader_maps=maps, history=2,
                                                   goal_reader_frame="both")).eval()
    reader = model.goal_reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)
    torch.nn.init.normal_((reader.choose or reader.film).weight, std=0.5)
    features, contexts = torch.randn(2, 2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    frames, camera = torch.rand(2, 2, 3, 32, 32), _camera(2)
    stats = model.position_mean, model.position_std
    with torch.no_grad():
        joint = reader.map_log_weights(features, contexts)
        assert joint.shape == (2, 2 * 256)
        torch.testing.assert_close(joint.exp().sum(-1), torch.ones(2))  # one map over both frames' cells
        # two equal frames: each cell's weight is half its weight in the frame alone, and the reading is the
        # frame's own
        twice = torch.stack([features[:, 0], features[:, 0]], 1)
        alone = reader.map_log_weights(features[:, 0], contexts)
        torch.testing.assert_close(reader.map_log_weights(twice, contexts),
                                   torch.cat([alone, alone], -1) - torch.log(torch.tensor(2.0)))
        one = reader(features[:, 0], frames[:, 0], *camera, contexts, *stats)
        two = reader(twice, torch.stack([frames[:, 0], frames[:, 0]], 1), *camera, contexts, *stats)
        torch.testing.assert_close(two.goal, one.goal)
        torch.testing.assert_close(two.log_weights, one.log_weights)
        # two frames: the pixel is of the map summed over them, the height each frame's glimpse's by its share
        reading = reader(features, frames, *camera, contexts, *stats)
        torch.testing.assert_close(reading.log_weights.flatten(1), torch.logsumexp(joint.view(2, 2, 256), 1))
        share = joint.view(2, 2, 256).exp().sum(-1)
        uv = expected_pixel(reading.log_weights.exp()[:, None])
        heights = torch.cat([reader.glimpse_height(frames[:, i], uv) for i in (0, 1)], -1)
        height = (share * heights).sum(-1, keepdim=True)
        found = lift_to_plane(uv, *camera, model.config.keypoint_plane_z + HEIGHT_SCALE * height)[:, 0]
        goal = COORD_BOUND * torch.tanh((found - stats[0]) / stats[1] / COORD_BOUND)
        torch.testing.assert_close(reading.goal, goal, atol=1e-5, rtol=0)
        assert (share - 0.5).abs().max() > 1e-3 and (heights[:, 0] - heights[:, 1]).abs().max() > 1e-3


def test_a_reader_of_both_frames_reads_the_start_frame_and_the_oldest():
    batch = _batch()
    model = _model_with_camera(READER_TINY.replace(goal_reader_frame="both")).eval()
    seen = {}
    hook = model.goal_reader.register_forward_hook(lambda _m, i, _o: seen.update(features=i[0], frame=i[1]))
    model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    hook.remove()
    assert seen["features"].shape == (3, 2, 32, 16, 16)
    torch.testing.assert_close(seen["frame"][:, 0], resize_images(batch["images"][:, -1], 32), atol=1e-5, rtol=0)
    torch.testing.assert_close(seen["frame"][:, 1], resize_images(batch["images"][:, 0], 32), atol=1e-5, rtol=0)
    # the oldest frame alone changes the goal it reads
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    changed = batch["images"].clone()
    changed[:, 0] = torch.rand_like(changed[:, 0])
    assert (model.read_goal(changed, batch["instruction"], batch["query_uv"])
            - model.read_goal(batch["images"], batch["instruction"], batch["query_uv"])).abs().max() > 1e-3
    with pytest.raises(RoboFlow4DError, match="goal_reader_frame 'both' needs goal_reader=true and history >= 2"):
        READER_TINY.replace(goal_reader_frame="both", history=1)


def test_a_reader_of_the_oldest_frame_reads_that_frame_with_the_keypoint_nets_features():
    batch = _batch()
    oldest = resize_images(batch["images"][:, 0], 32)
    for keypoint_oldest_frame, trunk_batches in ((False, [3, 3]), (True, [6])):
        config = READER_TINY.replace(goal_reader_frame="oldest", keypoint_oldest_frame=keypoint_oldest_frame)
        model = _model_with_camera(config).eval()
        seen, calls = {}, []
        hooks = [model.goal_reader.register_forward_hook(lambda _m, i, _o, s=seen: s.update(frame=i[1])),
                 model.keypoints.net[0].register_forward_hook(lambda _m, i, _o, c=calls: c.append(i[0].shape[0]))]
        condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
        for hook in hooks:
            hook.remove()
        torch.testing.assert_close(seen["frame"], oldest, atol=1e-5, rtol=0)
        assert calls == trunk_batches  # the oldest frame's features are computed once, for whom needs them
        assert condition.memory.shape[1] == 4 + 16 + 3 * config.keypoint_frames + 1
        # its reading is of that frame: another oldest frame, another goal
        changed = batch["images"].clone()
        changed[:, 0] = torch.rand_like(changed[:, 0])
        torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
        assert (model.read_goal(changed, batch["instruction"], batch["query_uv"])
                - model.read_goal(batch["images"], batch["instruction"], batch["query_uv"])).abs().max() > 1e-3
    with pytest.raises(RoboFlow4DError, match="goal_reader_frame must be 'start', 'oldest', 'both' or 'either'"):
        READER_TINY.replace(goal_reader_frame="first")
    with pytest.raises(RoboFlow4DError, match="goal_reader_frame 'oldest' needs goal_reader=true"):
        GOAL_TINY.replace(goal_reader_frame="oldest")


def test_with_an_offset_the_reader_looks_for_the_goal_minus_it_and_adds_it_back():
    offset = (0.01, -0.02, 0.07)
    model = _model_with_camera(READER_TINY.replace(goal_reader_offset=offset)).train()
    plain = _model_with_camera(READER_TINY).train()  # the same weights (seed 0), no offset
    batch = _batch()
    target = batch["flow"][:, :, -1].mean(1)
    camera = model.start_camera(3, (48, 48), None, target)
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    below, _ = project_to_image(target - torch.tensor(offset), *camera)
    torch.testing.assert_close(losses["goal_pixel"], pixel_loss(condition.goal_log_weights, below).mean())
    assert (losses["goal_pixel"] - plain.loss(batch, torch.Generator().manual_seed(0))["goal_pixel"]).abs() > 1e-4
    found = plain.eval().read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    read = model.eval().read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    torch.testing.assert_close(read, _bounded(model, _unbounded(plain, found) + torch.tensor(offset)), atol=1e-5,
                               rtol=0)
    # the offset is the config's, not a weight
    assert "goal_reader.offset" not in model.state_dict()
    with pytest.raises(RoboFlow4DError, match="goal_reader_offset must be three finite numbers"):
        READER_TINY.replace(goal_reader_offset=(0.0, 0.1))
    with pytest.raises(RoboFlow4DError, match="goal_reader_offset is the goal reader's"):
        GOAL_TINY.replace(goal_reader_offset=(0.0, 0.0, 0.07))


def _unbounded(model: RoboFlow4D, point: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`_bounded`."""
    normalised = (point - model.position_mean) / model.position_std
    return model.denormalise(COORD_BOUND * torch.atanh(normalised / COORD_BOUND))


def test_the_reader_report_measures_the_pixel_the_height_and_the_goal_against_the_target():
    from script_loader import load_script

    script = load_script("goal_reader_report")
    offset = (0.01, -0.02, 0.07)
    model = _model_with_camera(READER_TINY.replace(goal_reader_offset=offset, image_size=32)).eval()
    batch = _batch()
    items = [{key: value[i] for key, value in batch.items()} for i in range(3)]
    errors = script.reader_errors(model, items, np.arange(3))
    with torch.no_grad():
        condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    goal = batch["flow"][:, :, -1].mean(1)
    target = goal - torch.tensor(offset)
    camera = model.start_camera(3, (48, 48), None, goal)
    pixel = expected_pixel(condition.goal_log_weights.exp()[:, None])[:, 0]
    read = model.denormalise(condition.goal)
    np.testing.assert_allclose(errors[:, 0], ((pixel - project_to_image(target, *camera)[0]) * 32).norm(dim=-1),
                               rtol=1e-5)
    np.testing.assert_allclose(errors[:, 1], (read - torch.tensor(offset) - target)[:, 2].abs(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(errors[:, 2], (read - goal).norm(dim=-1), rtol=1e-5)
    assert np.all((errors[:, 3] > 0) & (errors[:, 3] <= 1))
    # the error split in two: the read pixel at the true height, the true pixel at the read height
    found = read - torch.tensor(offset)
    pixel_only = lift_to_plane(pixel[:, None], *camera, target[:, 2:3])[:, 0]
    true_uv = project_to_image(target, *camera)[0]
    height_only = lift_to_plane(true_uv[:, None], *camera, found[:, 2:3])[:, 0]
    np.testing.assert_allclose(errors[:, 4], (pixel_only - target).norm(dim=-1), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(errors[:, 5], (height_only - target).norm(dim=-1), rtol=1e-4, atol=1e-6)
    # along the true ray, only the height is off: never less than the height's own error
    assert np.all(errors[:, 5] >= errors[:, 1] - 1e-6)


def test_with_the_context_the_readers_height_follows_the_condition_as_well_as_the_glimpse():
    model = _model_with_camera(READER_TINY.replace(goal_reader_height_context=True)).eval()
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    frame, uv = torch.rand(2, 3, 32, 32), torch.full((2, 1, 2), 0.5)
    same = frame[[0, 0]]
    contexts = torch.randn(2, 3 * READER_TINY.dim)
    heights = model.goal_reader.glimpse_height(same, uv, contexts)
    assert (heights[0] - heights[1]).abs() > 1e-3  # one glimpse, two conditions
    plain = _model_with_camera(READER_TINY).eval()
    torch.nn.init.normal_(plain.goal_reader.height[-1].weight, std=0.5)
    heights = plain.goal_reader.glimpse_height(same, uv)
    torch.testing.assert_close(heights[0], heights[1])  # without it, the glimpse alone
    with pytest.raises(RoboFlow4DError, match="goal_reader_height_context is the goal reader's"):
        GOAL_TINY.replace(goal_reader_height_context=True)


def test_with_its_own_loss_the_height_is_trained_by_its_error_and_the_goals_x_y_train_only_the_map():
    height_tiny = READER_TINY.replace(diffusion=dataclasses.replace(READER_TINY.diffusion, lambda_goal_height=2.0))
    model, plain = _model_with_camera(height_tiny).train(), _model_with_camera(READER_TINY).train()
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    plain.load_state_dict(model.state_dict())
    features = torch.randn(3, 32, 16, 16)
    frame, camera, contexts = torch.rand(3, 3, 32, 32), _camera(3), torch.randn(3, 3 * READER_TINY.dim)
    stats = model.position_mean, model.position_std
    own = model.goal_reader(features, frame, *camera, contexts, *stats).goal
    joint = plain.goal_reader(features, frame, *camera, contexts, *stats).goal
    torch.testing.assert_close(own, joint, atol=0, rtol=0)  # the same goal either way
    own[:, :2].sum().backward()
    assert model.goal_reader.height[-1].weight.grad.abs().max() == 0  # exactly
    assert model.goal_reader.to_map[-1].weight.grad.abs().sum() > 0
    joint[:, :2].sum().backward()
    assert plain.goal_reader.height[-1].weight.grad.abs().sum() > 0  # without it, x and y move the height
    model.zero_grad()
    model.goal_reader(features, frame, *camera, contexts, *stats).goal[:, 2].sum().backward()
    assert model.goal_reader.height[-1].weight.grad.abs().sum() > 0
    # the loss: the squared error of the height in units of HEIGHT_SCALE, by its weight
    batch = _batch()
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    target = (batch["flow"][:, :, -1].mean(1) - model.position_mean) / model.position_std
    read = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal
    expected = ((read[:, 2] - target[:, 2]) * model.position_std[2] / HEIGHT_SCALE).square().mean()
    torch.testing.assert_close(losses["goal_height"], expected)
    torch.testing.assert_close(losses["total"], losses["diff"] + 1e-3 * losses["smooth"] + 0.5 * losses["align"]
                               + 0.5 * losses["goal"] + 0.1 * losses["goal_pixel"] + 2.0 * losses["goal_height"])
    with pytest.raises(RoboFlow4DError, match="lambda_goal_height trains the goal reader's height"):
        GOAL_TINY.replace(diffusion=dataclasses.replace(GOAL_TINY.diffusion, lambda_goal_height=1.0))
    with pytest.raises(RoboFlow4DError, match="lambda_goal_height must be >= 0"):
        DiffusionConfig(lambda_goal_height=-1.0)


def test_in_training_the_jittered_glimpse_is_taken_about_the_expected_pixel_and_planning_takes_it_there():
    model = _model_with_camera(READER_TINY.replace(goal_reader_glimpse_jitter=3.0)).train()
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    frame, uv = torch.rand(2, 3, 32, 32), torch.tensor([[[0.4, 0.5]], [[0.6, 0.3]]])
    shift = torch.tensor([[2.0, -1.0], [-3.0, 0.5]])
    # the pixels about the moved centre, beside the expected pixel itself
    crops = point_crops(frame, uv * 32 + shift[:, None], READER_TINY.keypoint_glimpse)
    by_hand = model.goal_reader.height(torch.cat([crops, uv * 2 - 1], dim=-1)).squeeze(-1)
    torch.testing.assert_close(model.goal_reader.glimpse_height(frame, uv, shift=shift), by_hand)
    assert (by_hand - model.goal_reader.glimpse_height(frame, uv)).abs().max() > 1e-4
    plain = _model_with_camera(READER_TINY).train()
    plain.load_state_dict(model.state_dict())
    batch = _batch()
    jittered = model.loss(batch, torch.Generator().manual_seed(0))
    still = plain.loss(batch, torch.Generator().manual_seed(0))
    assert (jittered["goal"] - still["goal"]).abs() > 1e-6  # another glimpse, another height
    model.eval(), plain.eval()
    reads = [m.read_goal(batch["images"], batch["instruction"], batch["query_uv"]) for m in (model, plain)]
    torch.testing.assert_close(*reads, atol=0, rtol=0)
    with pytest.raises(RoboFlow4DError, match="goal_reader_glimpse_jitter moves the goal reader's glimpse"):
        GOAL_TINY.replace(goal_reader_glimpse_jitter=2.0)
    with pytest.raises(RoboFlow4DError, match="goal_reader_glimpse_jitter must be >= 0"):
        READER_TINY.replace(goal_reader_glimpse_jitter=-1.0)


def test_the_glimpse_probe_reads_a_height_shown_in_the_glimpse_and_jitters_only_in_training():
    from script_loader import load_script

    script = load_script("glimpse_probe")
    generator = torch.Generator().manual_seed(0)
    height = torch.rand(96, generator=generator)
    uv = 0.3 + 0.4 * torch.rand(96, 2, generator=generator)
    frames = torch.zeros(96, 3, 32, 32)
    for i in range(96):  # a 3x3 patch whose brightness is the height, at the pixel
        x, y = (uv[i] * 32).long()
        frames[i, :, y - 1:y + 2, x - 1:x + 2] = height[i]
    crops, position = script.glimpses(frames, uv, 7, 0.0)
    torch.testing.assert_close(crops, point_crops(frames, (uv * 32)[:, None], 7)[:, 0])
    torch.testing.assert_close(position, uv * 2 - 1)
    moved, same_position = script.glimpses(frames, uv, 7, 2.0, torch.Generator().manual_seed(1))
    assert (moved - crops).abs().max() > 0.1 and torch.equal(same_position, position)
    data = frames.half(), uv, height
    train, val = (tuple(x[:64] for x in data), tuple(x[64:] for x in data))
    result = script.probe(train, val, 7, "mlp", 1.0, 400, 0)
    constant = (height[64:] - height[:64].mean()).abs().mean() * HEIGHT_SCALE
    assert result["jitter_px"] == 1.0 and result["val_mean_m"] < 0.5 * float(constant)


def test_in_training_the_glimpse_can_be_taken_at_the_goals_own_pixel():
    model = _model_with_camera(READER_TINY.replace(goal_reader_glimpse_at_goal=True)).train()
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    features, frame = torch.randn(2, 32, 16, 16), torch.rand(2, 3, 32, 32)
    camera, contexts = _camera(2), torch.randn(2, 3 * READER_TINY.dim)
    stats = model.position_mean, model.position_std
    reading = model.goal_reader(features, frame, *camera, contexts, *stats)
    expected = expected_pixel(reading.log_weights.exp()[:, None])[:, 0]
    at = torch.tensor([[0.2, 0.7], [0.8, 0.4]])
    placed = model.goal_reader(features, frame, *camera, contexts, *stats, glimpse_at=at)
    # the height from the glimpse there; the goal lifted from the map's expected pixel to it
    height = model.goal_reader.glimpse_height(frame, at[:, None])
    point = lift_to_plane(expected[:, None], *camera, READER_TINY.keypoint_plane_z + HEIGHT_SCALE * height)[:, 0]
    by_hand = COORD_BOUND * torch.tanh((point - model.position_mean) / model.position_std / COORD_BOUND)
    torch.testing.assert_close(placed.goal, by_hand, atol=1e-5, rtol=0)
    assert (placed.goal - reading.goal).abs().max() > 1e-4
    plain = _model_with_camera(READER_TINY).train()
    plain.load_state_dict(model.state_dict())
    batch = _batch()
    at_goal, still = (m.loss(batch, torch.Generator().manual_seed(0)) for m in (model, plain))
    assert (at_goal["goal"] - still["goal"]).abs() > 1e-6
    torch.testing.assert_close(at_goal["goal_pixel"], still["goal_pixel"])  # the map is not moved by it
    model.eval(), plain.eval()
    reads = [m.read_goal(batch["images"], batch["instruction"], batch["query_uv"]) for m in (model, plain)]
    torch.testing.assert_close(*reads, atol=0, rtol=0)  # planning reads at the expected pixel
    with pytest.raises(RoboFlow4DError, match="goal_reader_glimpse_at_goal places the goal reader's glimpse"):
        GOAL_TINY.replace(goal_reader_glimpse_at_goal=True)


VIEWS_TINY = READER_TINY.replace(goal_reader_frame="oldest", goal_reader_glimpse_at_goal=True,
                                 diffusion=dataclasses.replace(READER_TINY.diffusion, lambda_goal_height=1.0))


def _with_views(batch: dict, moved: torch.Tensor, follows: list[bool]) -> dict:
    """The batch with goal views of its own oldest frames, the marker moved by ``moved`` (B, 3)."""
    marker = torch.tensor([0.05, -0.02, 0.2]).expand(len(follows), 3)
    return {**batch, "view_image": batch["images"][:, 0].clone(), "marker": marker, "view_marker": marker + moved,
            "goal_follows_marker": torch.tensor(follows)}


def test_goal_views_are_read_with_the_samples_own_context_and_their_goals_move_with_the_marker():
    model = _model_with_camera(VIEWS_TINY).train()
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    batch = _batch()
    # the context the reader chose its map by is the one the condition hands on
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    features = model.keypoints.trunk(resize_images(batch["images"][:, 0], 32))
    torch.testing.assert_close(model.goal_reader.map_log_weights(features, condition.reader_context).view(3, 16, 16),
                               condition.goal_log_weights)
    # a view that is the frame itself, the marker where it is: the reader's own losses, exactly
    same = model.loss(_with_views(batch, torch.zeros(3, 3), [True] * 3), torch.Generator().manual_seed(0))
    torch.testing.assert_close(same["view_pixel"], same["goal_pixel"])
    torch.testing.assert_close(same["view_height"], same["goal_height"])
    plain = model.loss(batch, torch.Generator().manual_seed(0))
    assert "view_pixel" not in plain
    torch.testing.assert_close(same["total"] - plain["total"],
                               0.1 * same["view_pixel"] + 1.0 * same["view_height"])
    # a goal that follows the marker moves with it; one that does not stays
    target = model.normalise(batch["flow"][:, :, -1].mean(1))
    moved = torch.tensor([[0.03, 0.01, 0.05], [0.03, 0.01, 0.05], [-0.02, 0.04, 0.1]])
    follows = [True, False, True]
    views = goal_view_losses(model, _with_views(batch, moved, follows), condition.reader_context, target)
    shifted = target + moved * torch.tensor(follows, dtype=torch.float32)[:, None] / model.position_std
    by_hand = goal_view_losses(model, _with_views(batch, torch.zeros(3, 3), follows), condition.reader_context,
                               shifted)
    for key in ("view_pixel", "view_height"):
        torch.testing.assert_close(views[key], by_hand[key])
    unmoved = goal_view_losses(model, _with_views(batch, torch.zeros(3, 3), follows), condition.reader_context,
                               target)
    assert (views["view_pixel"] - unmoved["view_pixel"]).abs() > 1e-4
    with pytest.raises(RoboFlow4DError, match="goal views train a goal reader"):
        goal_view_losses(_model_with_camera(GOAL_TINY), _with_views(batch, moved, follows), None, target)
    with pytest.raises(RoboFlow4DError, match="lambda_goal_views must be >= 0"):
        DiffusionConfig(lambda_goal_views=-1.0)


def test_the_peak_pixel_is_the_expected_pixel_near_the_maps_most_probable_cell():
    weights = torch.zeros(2, 8, 16)
    weights[0, 2, 3], weights[0, 6, 13] = 0.6, 0.4  # two modes far apart
    weights[1] = torch.softmax(torch.randn(128, generator=torch.Generator().manual_seed(0)), 0).view(8, 16)
    whole = expected_pixel(weights[:, None])[:, 0]
    torch.testing.assert_close(peak_pixel(weights, 0), whole)
    near = peak_pixel(weights, 1)
    torch.testing.assert_close(near[0], torch.tensor([3.5 / 16, 2.5 / 8]))  # the stronger mode's centre
    assert (whole[0] - near[0]).norm() > 0.2  # the whole map's pixel lies between the modes
    # a window as large as the map is the whole map
    torch.testing.assert_close(peak_pixel(weights, 16), whole)
    # the gradient reaches the weights in the window, and only those
    leaf = weights[:1].clone().requires_grad_(True)
    peak_pixel(leaf, 1).sum().backward()
    assert leaf.grad[0, 6, 13] == 0 and leaf.grad[0, 1:4, 2:5].abs().sum() > 0


def test_the_reader_with_a_peak_lifts_the_pixel_near_its_maps_peak_and_is_checked(tmp_path):
    with pytest.raises(RoboFlow4DError, match="goal_reader_peak must be >= 0 .* needs goal_reader=true"):
        GOAL_TINY.replace(goal_reader_peak=2)
    with pytest.raises(RoboFlow4DError, match="goal_reader_peak must be >= 0"):
        READER_TINY.replace(goal_reader_peak=-1)
    model = _model_with_camera(READER_TINY)
    torch.nn.init.normal_(model.goal_reader.to_map[1].weight, std=2.0)  # a map with a peak and a spread
    model.eval().save_pretrained(tmp_path / "whole")
    batch = _batch()
    args = batch["images"], batch["instruction"], batch["query_uv"]
    whole = model.read_goal(*args)
    # the same weights read with a peak: a change of the saved config alone
    config = json.loads((tmp_path / "whole" / "config.json").read_text())
    config["model"]["goal_reader_peak"] = 1
    (tmp_path / "whole" / "config.json").write_text(json.dumps(config))
    peaked = RoboFlow4D.from_pretrained(tmp_path / "whole")
    condition = peaked.encode(*args)
    uv = peak_pixel(condition.goal_log_weights.exp(), 1)[:, None]
    on_plane = lift_to_plane(uv, *peaked.start_camera(3, (48, 48), None, uv), plane_z=READER_TINY.keypoint_plane_z)
    torch.testing.assert_close(peaked.read_goal(*args), _bounded(peaked, on_plane[:, 0]), atol=1e-5, rtol=0)
    assert (peaked.read_goal(*args) - whole).norm(dim=-1).max() > 1e-3


def test_with_a_spread_planning_reads_the_height_as_the_mean_of_nine_shifted_glimpses():
    with pytest.raises(RoboFlow4DError, match="goal_reader_glimpse_spread must be >= 0 .* needs goal_reader=true"):
        GOAL_TINY.replace(goal_reader_glimpse_spread=1.0)
    model = _model_with_camera(READER_TINY.replace(goal_reader_glimpse_spread=1.5))
    reader = model.goal_reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)  # a height that depends on the glimpse
    features, frame, camera = torch.randn(2, 32, 16, 16), torch.rand(2, 3, 32, 32), _camera(2)
    context, stats = torch.randn(2, 3 * READER_TINY.dim), (model.position_mean, model.position_std)
    at = torch.tensor([[0.4, 0.55], [0.6, 0.3]])
    with torch.no_grad():
        reader.eval()
        spread = reader(features, frame, *camera, context, *stats, glimpse_at=at).goal
        shifted = [reader.glimpse_height(frame, at[:, None], None, torch.tensor([[dx, dy]]).expand(2, 2))
                   for dx in (-1.5, 0.0, 1.5) for dy in (-1.5, 0.0, 1.5)]
        one = reader.glimpse_height(frame, at[:, None])
        reader.train()  # in training: one glimpse
        trained = reader(features, frame, *camera, context, *stats, glimpse_at=at).goal
    mean = torch.stack(shifted).mean(0)
    assert (mean - one).abs().max() > 1e-3  # the glimpses differ
    z = lambda goal: goal[:, 2] * model.position_std[2] + model.position_mean[2]  # noqa: E731
    plane = READER_TINY.keypoint_plane_z + READER_TINY.goal_reader_offset[2]
    for goal, height in ((spread, mean), (trained, one)):
        expect = model.position_std[2] * COORD_BOUND * torch.tanh(
            (plane + HEIGHT_SCALE * height[:, 0] - model.position_mean[2]) / model.position_std[2] / COORD_BOUND)
        torch.testing.assert_close(z(goal), expect + model.position_mean[2], atol=1e-5, rtol=0)


EITHER_TINY = READER_TINY.replace(goal_reader_frame="either",
                                  diffusion=dataclasses.replace(READER_TINY.diffusion, lambda_goal_height=1.0))


def test_an_either_reader_reads_each_frame_with_its_own_reader_and_gives_the_gated_one():
    from roboflow4d.model.frame_choice import GATE_BIAS, EitherReader, read_map

    model = _model_with_camera(EITHER_TINY).eval()
    reader = model.goal_reader
    assert isinstance(reader, EitherReader) and reader.offset is reader.oldest.offset
    for head in (reader.oldest, reader.start):
        torch.nn.init.normal_(head.height[-1].weight, std=0.5)
    features, contexts = torch.randn(2, 2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    frames, camera = torch.rand(2, 2, 3, 32, 32), _camera(2)
    rest = (*camera, contexts, model.position_mean, model.position_std)
    with torch.no_grad():
        old = reader.oldest(features[:, 1], frames[:, 1], *rest)
        new = reader.start(features[:, 0], frames[:, 0], *rest)
        reading = reader(features, frames, *rest)
        torch.testing.assert_close(reading.log_weights, torch.stack([old.log_weights, new.log_weights], 1))
        torch.testing.assert_close(reading.candidates, torch.stack([old.goal, new.goal], 1))
        assert (old.goal - new.goal).abs().max() > 1e-3  # two readers, two readings
        # at first the gate gives the oldest frame's reading, whatever the maps
        assert reader.gate(torch.zeros(1, 2)).item() == GATE_BIAS
        torch.testing.assert_close(reading.goal, old.goal)
        torch.testing.assert_close(reading.embed, old.embed)
        torch.testing.assert_close(read_map(reader, reading.log_weights), old.log_weights)
        # a gate that trusts the start frame's map where the oldest's is flat gives the start frame's reading
        flat = torch.stack([torch.zeros_like(features[0, 1]), features[1, 1]])  # a flat map for sample 0
        reading = reader(torch.stack([features[:, 0], flat], 1), frames, *rest)
        peaks = reading.log_weights[:, 0].flatten(1).max(-1).values
        assert peaks[0] == pytest.approx(-float(torch.log(torch.tensor(256.0))), abs=1e-5) and peaks[1] > peaks[0]
        reader.gate.weight.copy_(torch.tensor([[-10.0, 0.0]]))  # the start frame where the oldest's peak is low
        reader.gate.bias.fill_(5.0 * float(peaks.sum()))
        reading = reader(torch.stack([features[:, 0], flat], 1), frames, *rest)
        chose = reader.gate_logit(reading.log_weights) > 0
        assert chose.tolist() == [True, False]
        torch.testing.assert_close(reading.goal[0], reading.candidates[0, 1])
        torch.testing.assert_close(reading.goal[1], reading.candidates[1, 0])
        # one frame is the oldest frame's (goal views)
        torch.testing.assert_close(reader(features[:, 1], frames[:, 1], *rest).goal, old.goal)


def test_an_either_reader_trains_both_readers_and_the_gate_toward_the_nearer_reading():
    from roboflow4d.model.frame_choice import gate_loss

    model = _model_with_camera(EITHER_TINY).train()
    batch = _batch()
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    target = (batch["flow"][:, :, -1].mean(1) - model.position_mean) / model.position_std
    camera = model.start_camera(3, (48, 48), None, target)
    uv, _ = project_to_image(model.denormalise(target), *camera)
    torch.testing.assert_close(losses["goal_pixel"], sum(pixel_loss(condition.goal_log_weights[:, i], uv).mean()
                                                         for i in (0, 1)))
    goals = condition.goal_candidates
    torch.testing.assert_close(losses["goal"], sum((goals[:, i] - target).square().sum(-1).mean() for i in (0, 1)))
    nearer = ((goals[:, 1] - target).norm(dim=-1) < (goals[:, 0] - target).norm(dim=-1)).float()
    logit = model.goal_reader.gate_logit(condition.goal_log_weights)
    torch.testing.assert_close(losses["goal_gate"], torch.nn.functional.binary_cross_entropy_with_logits(
        logit, nearer))
    torch.testing.assert_close(gate_loss(model.goal_reader, condition.goal_log_weights, goals, target).mean(),
                               losses["goal_gate"])
    expected = losses["diff"] + 1e-3 * losses["smooth"] + 0.5 * losses["align"] + 0.5 * losses["goal"] + \
        0.1 * losses["goal_pixel"] + losses["goal_height"] + 0.5 * losses["goal_gate"]
    torch.testing.assert_close(losses["total"], expected)
    losses["total"].backward()
    for head in (model.goal_reader.oldest, model.goal_reader.start):
        assert head.to_map[-1].weight.grad.abs().sum() > 0 and head.height[-1].weight.grad.abs().sum() > 0
    assert model.goal_reader.gate.bias.grad.abs() > 0
    # the gate's loss does not reach the maps
    model.zero_grad()
    gate_loss(model.goal_reader, condition.goal_log_weights, goals, target).mean().backward(retain_graph=True)
    assert model.goal_reader.oldest.to_map[-1].weight.grad is None or \
        model.goal_reader.oldest.to_map[-1].weight.grad.abs().sum() == 0


FALLBACK_TINY = READER_TINY.replace(goal_reader_frame="oldest", goal_reader_fallback_peak=0.5)


def test_a_reader_that_falls_back_reads_the_start_frame_where_the_oldest_frames_map_is_flat():
    from roboflow4d.model.frame_choice import read_map, read_oldest_or_start, start_chosen

    model = _model_with_camera(FALLBACK_TINY).eval()
    reader = model.goal_reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)
    features, contexts = torch.randn(2, 2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    features[0, 1] = 0.0  # sample 0's oldest frame gives a flat map
    frames, camera = torch.rand(2, 2, 3, 32, 32), _camera(2)
    rest = (*camera, contexts, model.position_mean, model.position_std)
    with torch.no_grad():
        old = reader(features[:, 1], frames[:, 1], *rest)
        new = reader(features[:, 0], frames[:, 0], *rest)
        peaks = torch.stack([old.log_weights, new.log_weights], 1).flatten(2).max(-1).values.exp()
        assert peaks[0, 0] == pytest.approx(1 / 256, abs=1e-6) and peaks[0, 1] > peaks[0, 0]
        assert peaks[1, 0] > peaks[0, 0] and (old.goal - new.goal).abs().max() > 1e-3
        reader.fallback_peak = float(peaks[0, 0] + peaks[1, 0]) / 2  # flat for sample 0 alone
        reading = read_oldest_or_start(reader, features, frames, *rest)
        torch.testing.assert_close(reading.log_weights, torch.stack([old.log_weights, new.log_weights], 1))
        torch.testing.assert_close(reading.candidates, torch.stack([old.goal, new.goal], 1))
        assert start_chosen(reader, reading.log_weights).tolist() == [True, False]
        torch.testing.assert_close(reading.goal, torch.stack([new.goal[0], old.goal[1]]))
        torch.testing.assert_close(reading.embed, torch.stack([new.embed[0], old.embed[1]]))
        torch.testing.assert_close(read_map(reader, reading.log_weights),
                                   torch.stack([new.log_weights[0], old.log_weights[1]]))
        # a start frame less peaked than the flat oldest map is not fallen back on
        flat_start = features.clone()
        flat_start[0, 0] = 0.0
        assert not start_chosen(reader, read_oldest_or_start(reader, flat_start, frames, *rest).log_weights).any()
        reader.fallback_peak = 1e-9  # no map is that flat: the oldest frame's reading everywhere
        torch.testing.assert_close(read_oldest_or_start(reader, features, frames, *rest).goal, old.goal)


def test_a_model_that_falls_back_reads_both_frames_in_planning_alone_and_changes_no_weight():
    batch = _batch()
    model = _model_with_camera(FALLBACK_TINY.replace(goal_reader_fallback_peak=0.999)).eval()
    torch.nn.init.normal_(model.goal_reader.height[-1].weight, std=0.5)
    plain = _model_with_camera(FALLBACK_TINY.replace(goal_reader_fallback_peak=0.0)).eval()
    plain.load_state_dict(model.state_dict())
    assert set(model.state_dict()) == set(plain.state_dict())
    with torch.no_grad():
        condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
        alone = plain.encode(batch["images"], batch["instruction"], batch["query_uv"])
        assert condition.goal_log_weights.shape == (3, 2, 16, 16) and alone.goal_log_weights.shape == (3, 16, 16)
        # the oldest frame's reading is the plain model's; the goal is the more peaked map's
        torch.testing.assert_close(condition.goal_candidates[:, 0], alone.goal)
        torch.testing.assert_close(condition.goal_log_weights[:, 0], alone.goal_log_weights)
        peaks = condition.goal_log_weights.flatten(2).max(-1).values
        start = peaks[:, 1] > peaks[:, 0]
        torch.testing.assert_close(condition.goal, torch.where(start[:, None], condition.goal_candidates[:, 1],
                                                               condition.goal_candidates[:, 0]))
        # the losses read as trained, in eval mode too (validation): the plain model's, exactly
        for key, value in plain.loss(batch, torch.Generator().manual_seed(0)).items():
            torch.testing.assert_close(model.loss(batch, torch.Generator().manual_seed(0))[key], value)
        assert model.falls_back  # and planning still falls back afterwards
        model.train()  # training reads the oldest frame alone, as the plain model does
        assert model.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal_log_weights.dim() == 3
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(RoboFlow4DError, match="goal_reader_fallback_peak must be in \\[0, 1\\)"):
            FALLBACK_TINY.replace(goal_reader_fallback_peak=bad)
    with pytest.raises(RoboFlow4DError, match="needs goal_reader=true with goal_reader_frame='oldest'"):
        READER_TINY.replace(goal_reader_fallback_peak=0.2)


START_HEIGHT_TINY = FALLBACK_TINY.replace(goal_reader_start_height=True, diffusion=dataclasses.replace(
    READER_TINY.diffusion, lambda_goal_height=1.0))


def test_the_start_frames_glimpse_head_is_trained_on_the_start_frame_alone_and_reads_its_height():
    from roboflow4d.model.frame_choice import read_oldest_or_start
    from roboflow4d.model.goal_losses import glimpse_shift, reader_pixel, start_height_loss

    plain = _model_with_camera(START_HEIGHT_TINY.replace(goal_reader_start_height=False))
    model = _model_with_camera(START_HEIGHT_TINY).train()
    own = {k for k in model.state_dict() if ".start_height." in k}
    assert own and set(model.state_dict()) - own == set(plain.state_dict())
    for key, value in plain.state_dict().items():  # the other weights start as they would without it
        torch.testing.assert_close(model.state_dict()[key], value)
    torch.nn.init.normal_(model.goal_reader.start_height[-1].weight, std=0.5)
    batch = _batch()
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    # by hand: the start frame's glimpse at the goal's pixel, moved
    target = (batch["flow"][:, :, -1].mean(1) - model.position_mean) / model.position_std
    camera = model.start_camera(3, (48, 48), None, target)
    pixel = reader_pixel(model, target, camera)
    start = resize_images(batch["images"][:, -1], 32)
    shift = glimpse_shift(model, 3, torch.Generator().manual_seed(1), "cpu")
    height = model.goal_reader.glimpse_height(start, pixel[:, None], None, shift, model.goal_reader.start_height)
    goal_z = batch["flow"][:, :, -1].mean(1)[:, 2] - START_HEIGHT_TINY.goal_reader_offset[2]
    expect = (height[:, 0] - (goal_z - START_HEIGHT_TINY.keypoint_plane_z) / HEIGHT_SCALE).square()
    torch.testing.assert_close(start_height_loss(model, batch["images"], target, pixel, shift, None), expect)
    assert "goal_start_height" in losses and losses["goal_start_height"] > 0
    # its loss reaches its own head alone
    model.zero_grad()
    start_height_loss(model, batch["images"], target, pixel, shift, None).mean().backward()
    reached = {name for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached and all(".start_height." in name for name in reached)
    assert model.goal_reader.start_height[-1].weight.grad.abs().sum() > 0
    # planning reads the start frame's height with it, the oldest frame's with the reader's own
    model.eval()
    features, contexts = torch.randn(2, 2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    frames, camera = torch.rand(2, 2, 3, 32, 32), _camera(2)
    rest = (*camera, contexts, model.position_mean, model.position_std)
    with torch.no_grad():
        reading = read_oldest_or_start(model.goal_reader, features, frames, *rest)
        old = model.goal_reader(features[:, 1], frames[:, 1], *rest)
        new = model.goal_reader(features[:, 0], frames[:, 0], *rest, start_frame=True)
        other_head = model.goal_reader(features[:, 0], frames[:, 0], *rest)
    torch.testing.assert_close(reading.candidates, torch.stack([old.goal, new.goal], 1))
    assert (new.goal[:, 2] - other_head.goal[:, 2]).abs().min() > 1e-4
    with pytest.raises(RoboFlow4DError, match="goal_reader_start_height trains a glimpse head of the start frame"):
        FALLBACK_TINY.replace(goal_reader_start_height=True)  # no height loss of its own


def test_the_start_frames_glimpse_head_may_read_a_wider_glimpse():
    model = _model_with_camera(START_HEIGHT_TINY.replace(goal_reader_start_glimpse=9)).eval()
    reader = model.goal_reader
    assert reader.height[0].in_features == 3 * 5 ** 2 + 2 and reader.start_height[0].in_features == 3 * 9 ** 2 + 2
    torch.nn.init.normal_(reader.start_height[-1].weight, std=0.5)
    frame, uv = torch.rand(2, 3, 32, 32), torch.tensor([[[0.4, 0.6]], [[0.5, 0.5]]])
    wide = reader.glimpse_height(frame, uv, head=reader.start_height)
    changed = frame.clone()  # a pixel 4 from the centre: in the 9 px glimpse, not in the 5 px one
    centre = (uv[0, 0] * 32).long()
    changed[0, :, centre[1] + 4, centre[0]] += 0.5
    assert (reader.glimpse_height(changed, uv, head=reader.start_height) - wide)[0].abs() > 1e-5
    torch.testing.assert_close(reader.glimpse_height(changed, uv), reader.glimpse_height(frame, uv))
    with pytest.raises(RoboFlow4DError, match="goal_reader_start_glimpse must be >= 0"):
        FALLBACK_TINY.replace(goal_reader_start_glimpse=9)


def test_the_start_frames_glimpse_head_may_be_trained_on_goal_views_too():
    config = START_HEIGHT_TINY.replace(goal_reader_glimpse_at_goal=True)
    model = _model_with_camera(config.replace(goal_reader_start_views=True)).train()
    torch.nn.init.normal_(model.goal_reader.start_height[-1].weight, std=0.5)
    batch = _batch()
    # a view that is the start frame itself, the marker where it is: the head's own start-frame loss, exactly
    start_view = {**_with_views(batch, torch.zeros(3, 3), [True] * 3), "view_image": batch["images"][:, -1].clone()}
    losses = model.loss(start_view, torch.Generator().manual_seed(0))
    torch.testing.assert_close(losses["view_start_height"], losses["goal_start_height"])
    without = _model_with_camera(config)
    without.load_state_dict(model.state_dict())
    plain = without.train().loss(start_view, torch.Generator().manual_seed(0))
    assert "view_start_height" not in plain
    torch.testing.assert_close(losses["total"] - plain["total"],
                               config.diffusion.lambda_goal_views * 1.0 * losses["view_start_height"])
    # a view whose goal moved up: the head is asked for that height, and its loss reaches it alone
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    target = model.normalise(batch["flow"][:, :, -1].mean(1))
    up = torch.tensor([[0.0, 0.0, 0.1]]).expand(3, 3)
    views = goal_view_losses(model, _with_views(batch, up, [True] * 3), condition.reader_context, target)
    still = goal_view_losses(model, _with_views(batch, torch.zeros(3, 3), [True] * 3), condition.reader_context,
                             target)
    assert (views["view_start_height"] - still["view_start_height"]).abs() > 1e-4
    model.zero_grad()
    views["view_start_height"].backward()
    reached = {name for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached and all(".start_height." in name for name in reached)
    with pytest.raises(RoboFlow4DError, match="goal_reader_start_views trains the start frame's glimpse head"):
        FALLBACK_TINY.replace(goal_reader_start_views=True)


def test_carry_views_train_the_start_frames_head_on_the_samples_whose_goal_follows_the_marker():
    from roboflow4d.model.goal_losses import reader_pixel, start_height_loss, start_view_loss

    model = _model_with_camera(START_HEIGHT_TINY.replace(goal_reader_glimpse_at_goal=True)).train()
    torch.nn.init.normal_(model.goal_reader.start_height[-1].weight, std=0.5)
    batch = _with_views(_batch(), torch.zeros(3, 3), [True, False, True])
    target = model.normalise(batch["flow"][:, :, -1].mean(1))
    camera = model.start_camera(3, (48, 48), None, target)
    # a carry view that is the start frame itself, the marker where it is: the start-frame loss of the
    # samples that follow the marker, averaged over them
    same = {**batch, "start_view_image": batch["images"][:, -1].clone(), "start_view_marker": batch["marker"].clone()}
    errors = start_height_loss(model, batch["images"], target, reader_pixel(model, target, camera), None, None)
    torch.testing.assert_close(start_view_loss(model, same, target, camera, None), (errors[0] + errors[2]) / 2)
    # the sample whose goal stays (the reach's cube) adds nothing, wherever its view's marker is
    elsewhere = same["start_view_marker"].clone()
    elsewhere[1] += torch.tensor([0.05, 0.0, 0.1])
    torch.testing.assert_close(start_view_loss(model, {**same, "start_view_marker": elsewhere}, target, camera, None),
                               start_view_loss(model, same, target, camera, None))
    elsewhere[0] += torch.tensor([0.0, 0.0, 0.1])
    moved = start_view_loss(model, {**same, "start_view_marker": elsewhere}, target, camera, None)
    assert (moved - start_view_loss(model, same, target, camera, None)).abs() > 1e-4
    # it is one of the goal views' losses, weighted by the height's weight
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    views = goal_view_losses(model, same, condition.reader_context, target)
    torch.testing.assert_close(views["start_view_height"], start_view_loss(model, same, target, camera, None))
    with pytest.raises(RoboFlow4DError, match="carry views train the start frame's glimpse head"):
        start_view_loss(_model_with_camera(VIEWS_TINY), same, target, camera, None)


def test_the_reader_report_of_an_either_reader_is_of_the_reading_its_gate_chose():
    from script_loader import load_script

    script = load_script("goal_reader_report")
    model = _model_with_camera(EITHER_TINY.replace(image_size=32)).eval()
    batch = _batch()
    items = [{key: value[i] for key, value in batch.items()} for i in range(3)]
    with torch.no_grad():
        model.goal_reader.gate.bias.fill_(100.0)  # the start frame's reading, always
        condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    errors = script.reader_errors(model, items, np.arange(3))
    np.testing.assert_array_equal(errors[:, 6], np.ones(3))
    goal = batch["flow"][:, :, -1].mean(1)
    camera = model.start_camera(3, (48, 48), None, goal)
    pixel = expected_pixel(condition.goal_log_weights[:, 1].exp()[:, None])[:, 0]  # the start frame's map
    np.testing.assert_allclose(errors[:, 0], ((pixel - project_to_image(goal, *camera)[0]) * 32).norm(dim=-1),
                               rtol=1e-5)
    read = model.denormalise(condition.goal_candidates[:, 1])
    np.testing.assert_allclose(errors[:, 2], (read - goal).norm(dim=-1), rtol=1e-5)


def test_the_glimpse_probe_points_from_a_glimpse_back_to_the_pixel():
    from script_loader import load_script

    script = load_script("glimpse_probe")
    generator = torch.Generator().manual_seed(0)
    uv = 0.3 + 0.4 * torch.rand(128, 2, generator=generator)
    frames = torch.zeros(128, 3, 32, 32)
    for i in range(128):  # a bright 3x3 patch centred on the pixel
        x, y = (uv[i] * 32).long()
        uv[i] = (torch.stack([x, y]) + 0.5) / 32
        frames[i, :, y - 1:y + 2, x - 1:x + 2] = 1.0
    found = uv + (torch.rand(128, 2, generator=generator) * 2 - 1) * 3 / 32  # a reader up to 3 px off
    data = frames.half(), uv, torch.zeros(128), found
    train, val = (tuple(x[:96] for x in data), tuple(x[96:] for x in data))
    row = script.probe_offset(train, val, 9, "conv", 3.0, 300, 0)
    assert row["val_pass0_mean_px"] > 1.0 and row["val_pass1_mean_px"] < 0.5 * row["val_pass0_mean_px"]
    assert row["head"] == "conv offset" and row["side"] == 9
