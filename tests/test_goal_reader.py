"""The goal reader: the goal's pixel as a target, the cross-entropy to it, and a model that reads its goal so."""


import pytest
import torch
from tiny import GOAL_TINY, READER_TINY, START_TINY, camera_pair, model_with_camera, reader_config, tiny_batch

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.encoders import point_crops, resize_images
from roboflow4d.model.flow_space import project_to_image
from roboflow4d.model.goal.config import GoalConfig, ReaderConfig, ReadoutConfig
from roboflow4d.model.goal.keypoints import COORD_BOUND, HEIGHT_SCALE, expected_pixel, lift_to_plane
from roboflow4d.model.goal.module import GoalDraw
from roboflow4d.model.goal.reader import falls_back, pixel_loss, pixel_target, read_oldest_or_start
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.model.summary import parameter_table


def _target(model: RoboFlow4D, batch: dict) -> torch.Tensor:
    """The batch's goals, normalised: the points' mean at the last keyframe."""
    return (batch["flow"][:, :, -1].mean(1) - model.position_mean) / model.position_std


def test_the_goal_reader_is_checked():
    with pytest.raises(RoboFlow4DError, match="reads the goal's height from a glimpse: set goal.glimpse"):
        GoalConfig(reader=ReaderConfig())
    with pytest.raises(RoboFlow4DError, match="reads the oldest history frame: it needs history >= 2"):
        READER_TINY.replace(history=1)
    with pytest.raises(RoboFlow4DError, match="offset must be three finite numbers"):
        ReaderConfig(offset=(0.0, 0.1))
    with pytest.raises(RoboFlow4DError, match="maps must be >= 1"):
        ReaderConfig(maps=0)
    with pytest.raises(RoboFlow4DError, match="glimpse_jitter must be >= 0"):
        ReaderConfig(glimpse_jitter=-1.0)
    with pytest.raises(RoboFlow4DError, match="lambda_height > 0"):
        ReaderConfig(lambda_height=0.0)
    with pytest.raises(RoboFlow4DError, match="fallback_peak reads the start frame with its own glimpse head"):
        ReaderConfig(readout=ReadoutConfig(fallback_peak=0.2))
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(RoboFlow4DError, match=r"fallback_peak must be in \[0, 1\)"):
            ReadoutConfig(fallback_peak=bad)
    with pytest.raises(RoboFlow4DError, match="glimpse_spread must be >= 0"):
        ReadoutConfig(glimpse_spread=-1.0)


def test_projecting_a_lifted_pixel_gives_the_pixel_back():
    uv = torch.tensor([[[0.3, 0.6]], [[0.55, 0.45]]])
    points = lift_to_plane(uv, *camera_pair(2), plane_z=torch.tensor([[0.02], [0.2]]))
    torch.testing.assert_close(project_to_image(points[:, 0], *camera_pair(2))[0], uv[:, 0], atol=1e-6, rtol=0)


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


def _bounded(model: RoboFlow4D, point: torch.Tensor) -> torch.Tensor:
    """A world point (B, 3) as a reader gives it: normalised, softly bounded, back in metres."""
    normalised = (point - model.position_mean) / model.position_std
    return model.denormalise(COORD_BOUND * torch.tanh(normalised / COORD_BOUND))


def _unbounded(model: RoboFlow4D, point: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`_bounded`."""
    normalised = (point - model.position_mean) / model.position_std
    return model.denormalise(COORD_BOUND * torch.atanh(normalised / COORD_BOUND))


def test_the_reader_lifts_its_expected_pixel_to_the_height_its_glimpse_reads(tmp_path):
    model = model_with_camera(READER_TINY)
    assert model.goal.pointer is None
    batch = tiny_batch()
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    log_weights = condition.goal.reading.log_weights
    assert log_weights.shape == (3, 16, 16) and condition.goal.reading.candidates is None
    assert condition.memory.shape == (3, 4 + 16 + 3 + 1, 32)  # + the goal's token
    torch.testing.assert_close(log_weights.exp().sum((1, 2)), torch.ones(3))
    # a new reader: its height starts at zero, so the goal is its expected pixel lifted to the plane
    uv = expected_pixel(log_weights.exp()[:, None])
    start_camera = model.start_camera(3, (48, 48), None, uv)
    on_plane = lift_to_plane(uv, *start_camera, plane_z=READER_TINY.goal.plane_z)[:, 0]
    torch.testing.assert_close(model.read_goal(batch["images"], batch["instruction"], batch["query_uv"]),
                               _bounded(model, on_plane), atol=1e-5, rtol=0)
    # a height read from the glimpse lifts the goal along the same ray
    with torch.no_grad():
        model.goal.reader.height[-1].bias.fill_(0.5)
    lifted = model.read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    higher = lift_to_plane(uv, *start_camera, plane_z=READER_TINY.goal.plane_z + 0.5 * HEIGHT_SCALE)[:, 0]
    torch.testing.assert_close(lifted, _bounded(model, higher), atol=1e-5, rtol=0)
    assert (lifted[:, 2] - _bounded(model, on_plane)[:, 2] > 0.02).all()
    # rebuilt exactly, and counted
    model.eval().save_pretrained(tmp_path / "m")
    again = RoboFlow4D.from_pretrained(tmp_path / "m").read_goal(batch["images"], batch["instruction"],
                                                                  batch["query_uv"])
    torch.testing.assert_close(again, lifted, atol=0, rtol=0)
    assert ("goal: reader", sum(p.numel() for p in model.goal.reader.parameters())) in parameter_table(model)


def test_with_several_maps_the_condition_only_chooses_among_maps_of_the_frame():
    model = model_with_camera(READER_TINY).eval()
    reader = model.goal.reader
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
    reading = reader(same, torch.rand(2, 3, 32, 32), *camera_pair(2), contexts, model.position_mean, model.position_std)
    torch.testing.assert_close(reading.log_weights.flatten(1), chosen)
    # a given goal changes what the FlowDiT is told, not the reading
    given = reader(same, torch.rand(2, 3, 32, 32), *camera_pair(2), contexts, model.position_mean, model.position_std,
                   torch.full((2, 3), 0.3))
    torch.testing.assert_close(given.goal, reading.goal)
    assert (given.embed - reading.embed).abs().max() > 1e-3


def test_a_reader_trained_on_one_scene_finds_its_goals_pixel():
    torch.manual_seed(0)
    model = model_with_camera(READER_TINY).train()
    batch = tiny_batch(b=2)
    batch["images"][:] = 0.2
    goal = torch.tensor([0.05, -0.04, 0.08])  # metres, world; its pixel is where the scene is bright
    camera = model.start_camera(2, (48, 48), None, goal)
    exact = project_to_image(goal.expand(2, 3), *camera)[0][0] * 48
    u, v = exact.floor().long().tolist()
    batch["images"][:, :, :, v - 2:v + 3, u - 2:u + 3] = 1.0
    batch["flow"] = goal.expand(2, 6, 5, 3).clone() + torch.randn(2, 6, 5, 3) * 1e-3
    parameters = [*model.goal.reader.parameters(), *model.goal.keypoints.parameters()]
    optimiser = torch.optim.Adam(parameters, lr=1e-2)
    for step in range(60):
        optimiser.zero_grad()
        loss = model.loss(batch, torch.Generator().manual_seed(step))
        (loss["goal_pixel"] + loss["goal"] + loss["goal_height"]).backward()
        optimiser.step()
    read = model.eval().read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    pixel = project_to_image(read, *camera)[0] * 48
    assert (pixel - exact).abs().max() < 1.0, (pixel, exact)
    assert (read - goal).norm(dim=-1).max() < 0.03, read


def test_with_an_offset_the_reader_looks_for_the_goal_minus_it_and_adds_it_back():
    offset = (0.01, -0.02, 0.07)
    model = model_with_camera(reader_config(offset=offset)).train()
    plain = model_with_camera(READER_TINY).train()  # the same weights (seed 0), no offset
    batch = tiny_batch()
    target = batch["flow"][:, :, -1].mean(1)
    camera = model.start_camera(3, (48, 48), None, target)
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    below, _ = project_to_image(target - torch.tensor(offset), *camera)
    torch.testing.assert_close(losses["goal_pixel"], pixel_loss(condition.goal.reading.log_weights, below).mean())
    assert (losses["goal_pixel"] - plain.loss(batch, torch.Generator().manual_seed(0))["goal_pixel"]).abs() > 1e-4
    found = plain.eval().read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    read = model.eval().read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    torch.testing.assert_close(read, _bounded(model, _unbounded(plain, found) + torch.tensor(offset)), atol=1e-5,
                               rtol=0)
    assert "goal.reader.offset" not in model.state_dict()  # the offset is the config's, not a weight


def test_the_height_is_trained_by_its_own_error_and_the_goals_x_y_train_only_the_map():
    model = model_with_camera(reader_config(lambda_height=2.0)).train()
    reader = model.goal.reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)
    features = torch.randn(3, 32, 16, 16)
    frame, camera, contexts = torch.rand(3, 3, 32, 32), camera_pair(3), torch.randn(3, 3 * READER_TINY.dim)
    stats = model.position_mean, model.position_std
    reader(features, frame, *camera, contexts, *stats).goal[:, :2].sum().backward()
    assert reader.height[-1].weight.grad.abs().max() == 0  # exactly
    assert reader.to_map[-1].weight.grad.abs().sum() > 0
    model.zero_grad()
    reader(features, frame, *camera, contexts, *stats).goal[:, 2].sum().backward()
    assert reader.height[-1].weight.grad.abs().sum() > 0
    # the losses: the map's cross-entropy to the goal's pixel, the height's squared error in units of
    # HEIGHT_SCALE, each by its weight
    batch = tiny_batch()
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    target = _target(model, batch)
    uv, _ = project_to_image(model.denormalise(target), *model.start_camera(3, (48, 48), None, target))
    # in training the height is read at the goal's own pixel
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"], draw=GoalDraw(None, uv, None))
    torch.testing.assert_close(losses["goal_pixel"], pixel_loss(condition.goal.reading.log_weights, uv).mean())
    read = condition.goal.reading.goal
    expected = ((read[:, 2] - target[:, 2]) * model.position_std[2] / HEIGHT_SCALE).square().mean()
    torch.testing.assert_close(losses["goal_height"], expected)
    torch.testing.assert_close(losses["total"], losses["diff"] + 1e-3 * losses["smooth"] + 0.5 * losses["align"]
                               + 0.5 * losses["goal"] + 0.1 * losses["goal_pixel"] + 2.0 * losses["goal_height"])
    model.zero_grad()
    losses["goal_pixel"].backward(retain_graph=True)
    assert reader.to_map[-1].weight.grad.abs().sum() > 0
    assert model.goal.keypoints.net[0].weight.grad.abs().sum() > 0  # the keypoint net's features learn it too
    assert reader.height[0].weight.grad is None  # the map's loss does not reach the height


def test_in_training_the_glimpse_is_taken_at_the_goals_pixel_jittered_and_planning_takes_it_at_the_map():
    model = model_with_camera(reader_config(glimpse_jitter=3.0)).train()
    reader = model.goal.reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)
    frame, uv = torch.rand(2, 3, 32, 32), torch.tensor([[[0.4, 0.5]], [[0.6, 0.3]]])
    shift = torch.tensor([[2.0, -1.0], [-3.0, 0.5]])
    # the pixels about the moved centre, beside the pixel itself
    crops = point_crops(frame, uv * 32 + shift[:, None], READER_TINY.goal.glimpse)
    by_hand = reader.height(torch.cat([crops, uv * 2 - 1], dim=-1)).squeeze(-1)
    torch.testing.assert_close(reader.glimpse_height(frame, uv, shift=shift), by_hand)
    assert (by_hand - reader.glimpse_height(frame, uv)).abs().max() > 1e-4
    # the height from the glimpse at a given pixel; the goal lifted from the map's expected pixel to it
    features, camera = torch.randn(2, 32, 16, 16), camera_pair(2)
    contexts, stats = torch.randn(2, 3 * READER_TINY.dim), (model.position_mean, model.position_std)
    reading = reader(features, frame, *camera, contexts, *stats)
    expected = expected_pixel(reading.log_weights.exp()[:, None])[:, 0]
    at = torch.tensor([[0.2, 0.7], [0.8, 0.4]])
    placed = reader(features, frame, *camera, contexts, *stats, glimpse_at=at)
    height = reader.glimpse_height(frame, at[:, None])
    point = lift_to_plane(expected[:, None], *camera, READER_TINY.goal.plane_z + HEIGHT_SCALE * height)[:, 0]
    by_hand = COORD_BOUND * torch.tanh((point - model.position_mean) / model.position_std / COORD_BOUND)
    torch.testing.assert_close(placed.goal, by_hand, atol=1e-5, rtol=0)
    assert (placed.goal - reading.goal).abs().max() > 1e-4
    # the jitter changes the training goal, not the map's loss, and planning is the same
    plain = model_with_camera(READER_TINY).train()
    plain.load_state_dict(model.state_dict())
    batch = tiny_batch()
    jittered, still = (m.loss(batch, torch.Generator().manual_seed(0)) for m in (model, plain))
    assert (jittered["goal_height"] - still["goal_height"]).abs() > 1e-6
    torch.testing.assert_close(jittered["goal_pixel"], still["goal_pixel"])
    model.eval(), plain.eval()
    reads = [m.read_goal(batch["images"], batch["instruction"], batch["query_uv"]) for m in (model, plain)]
    torch.testing.assert_close(*reads, atol=0, rtol=0)


def test_the_reader_reads_the_oldest_frame_with_the_keypoint_nets_features():
    model = model_with_camera(READER_TINY).eval()
    batch = tiny_batch()
    seen = {}
    hook = model.goal.reader.register_forward_hook(lambda _m, i, _o: seen.update(frame=i[1]))
    model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    hook.remove()
    torch.testing.assert_close(seen["frame"], resize_images(batch["images"][:, 0], 32), atol=1e-5, rtol=0)
    changed = batch["images"].clone()  # another oldest frame, another goal
    changed[:, 0] = torch.rand_like(changed[:, 0])
    torch.nn.init.normal_(model.goal.reader.height[-1].weight, std=0.5)
    assert (model.read_goal(changed, batch["instruction"], batch["query_uv"])
            - model.read_goal(batch["images"], batch["instruction"], batch["query_uv"])).abs().max() > 1e-3


def _with_views(batch: dict, moved: torch.Tensor, follows: list[bool]) -> dict:
    """The batch with goal views of its own oldest frames, the marker moved by ``moved`` (B, 3)."""
    marker = torch.tensor([0.05, -0.02, 0.2]).expand(len(follows), 3)
    return {**batch, "view_image": batch["images"][:, 0].clone(), "marker": marker, "view_marker": marker + moved,
            "goal_follows_marker": torch.tensor(follows)}


def _view_losses(model: RoboFlow4D, batch: dict, target: torch.Tensor) -> dict:
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    camera = model.start_camera(len(target), (48, 48), None, target)
    return model.goal.view_losses(batch, condition.goal, target, camera, model.position_mean, model.position_std,
                                  None)[0]


def test_goal_views_are_read_with_the_samples_own_context_and_their_goals_move_with_the_marker():
    model = model_with_camera(READER_TINY).train()
    torch.nn.init.normal_(model.goal.reader.height[-1].weight, std=0.5)
    batch = tiny_batch()
    # the context the reader chose its map by is the one the encoding hands on
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    features = model.goal.keypoints.trunk(resize_images(batch["images"][:, 0], 32))
    torch.testing.assert_close(model.goal.reader.map_log_weights(features, condition.goal.context).view(3, 16, 16),
                               condition.goal.reading.log_weights)
    # a view that is the frame itself, the marker where it is: the reader's own losses, exactly
    same = model.loss(_with_views(batch, torch.zeros(3, 3), [True] * 3), torch.Generator().manual_seed(0))
    torch.testing.assert_close(same["view_pixel"], same["goal_pixel"])
    torch.testing.assert_close(same["view_height"], same["goal_height"])
    plain = model.loss(batch, torch.Generator().manual_seed(0))
    assert "view_pixel" not in plain
    torch.testing.assert_close(same["total"] - plain["total"], 0.1 * same["view_pixel"] + 1.0 * same["view_height"])
    # a goal that follows the marker moves with it; one that does not stays
    target = model.normalise(batch["flow"][:, :, -1].mean(1))
    moved = torch.tensor([[0.03, 0.01, 0.05], [0.03, 0.01, 0.05], [-0.02, 0.04, 0.1]])
    follows = [True, False, True]
    views = _view_losses(model, _with_views(batch, moved, follows), target)
    shifted = target + moved * torch.tensor(follows, dtype=torch.float32)[:, None] / model.position_std
    by_hand = _view_losses(model, _with_views(batch, torch.zeros(3, 3), follows), shifted)
    for key in ("view_pixel", "view_height"):
        torch.testing.assert_close(views[key], by_hand[key])
    unmoved = _view_losses(model, _with_views(batch, torch.zeros(3, 3), follows), target)
    assert (views["view_pixel"] - unmoved["view_pixel"]).abs() > 1e-4
    with pytest.raises(RoboFlow4DError, match="goal views train a goal reader"):
        model_with_camera(GOAL_TINY).goal.view_losses(_with_views(batch, moved, follows), None, target, None,
                                                       None, None, None)


def test_with_a_spread_planning_reads_the_height_as_the_mean_of_nine_shifted_glimpses():
    model = model_with_camera(reader_config(readout=ReadoutConfig(glimpse_spread=1.5)))
    reader = model.goal.reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)  # a height that depends on the glimpse
    features, frame, camera = torch.randn(2, 32, 16, 16), torch.rand(2, 3, 32, 32), camera_pair(2)
    context, stats = torch.randn(2, 3 * READER_TINY.dim), (model.position_mean, model.position_std)
    at = torch.tensor([[0.4, 0.55], [0.6, 0.3]])
    with torch.no_grad():
        reader.eval()
        spread = reader(features, frame, *camera, context, *stats, glimpse_at=at).goal
        shifted = [reader.glimpse_height(frame, at[:, None], torch.tensor([[dx, dy]]).expand(2, 2))
                   for dx in (-1.5, 0.0, 1.5) for dy in (-1.5, 0.0, 1.5)]
        one = reader.glimpse_height(frame, at[:, None])
        reader.train()  # in training: one glimpse
        trained = reader(features, frame, *camera, context, *stats, glimpse_at=at).goal
    mean = torch.stack(shifted).mean(0)
    assert (mean - one).abs().max() > 1e-3  # the glimpses differ
    z = lambda goal: goal[:, 2] * model.position_std[2] + model.position_mean[2]  # noqa: E731
    for goal, height in ((spread, mean), (trained, one)):
        expect = model.position_std[2] * COORD_BOUND * torch.tanh(
            (READER_TINY.goal.plane_z + HEIGHT_SCALE * height[:, 0] - model.position_mean[2]) / model.position_std[2]
            / COORD_BOUND)
        torch.testing.assert_close(z(goal), expect + model.position_mean[2], atol=1e-5, rtol=0)


def test_a_reader_that_falls_back_reads_the_start_frame_where_the_oldest_frames_map_is_flat():
    model = model_with_camera(START_TINY).eval()
    reader = model.goal.reader
    torch.nn.init.normal_(reader.height[-1].weight, std=0.5)
    features, contexts = torch.randn(2, 2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    features[0, 1] = 0.0  # sample 0's oldest frame gives a flat map
    frames, camera = torch.rand(2, 2, 3, 32, 32), camera_pair(2)
    rest = (*camera, contexts, model.position_mean, model.position_std)
    with torch.no_grad():
        old = reader(features[:, 1], frames[:, 1], *rest)
        new = reader(features[:, 0], frames[:, 0], *rest, start_frame=True)
        peaks = torch.stack([old.log_weights, new.log_weights], 1).flatten(2).max(-1).values.exp()
        assert peaks[0, 0] == pytest.approx(1 / 256, abs=1e-6) and peaks[0, 1] > peaks[0, 0]
        assert peaks[1, 0] > peaks[0, 0] and (old.goal - new.goal).abs().max() > 1e-3
        reader.readout = ReadoutConfig(fallback_peak=float(peaks[0, 0] + peaks[1, 0]) / 2)  # flat for sample 0
        reading = read_oldest_or_start(reader, features, frames, *rest)
        torch.testing.assert_close(reading.log_weights, torch.stack([old.log_weights, new.log_weights], 1))
        torch.testing.assert_close(reading.candidates, torch.stack([old.goal, new.goal], 1))
        assert falls_back(reading.log_weights, reader.readout.fallback_peak).tolist() == [True, False]
        torch.testing.assert_close(reading.goal, torch.stack([new.goal[0], old.goal[1]]))
        torch.testing.assert_close(reading.embed, torch.stack([new.embed[0], old.embed[1]]))
        # a start frame less peaked than the flat oldest map is not fallen back on
        flat_start = features.clone()
        flat_start[0, 0] = 0.0
        reading = read_oldest_or_start(reader, flat_start, frames, *rest)
        assert not falls_back(reading.log_weights, reader.readout.fallback_peak).any()
        reader.readout = ReadoutConfig(fallback_peak=1e-9)  # no map is that flat: the oldest frame's reading
        torch.testing.assert_close(read_oldest_or_start(reader, features, frames, *rest).goal, old.goal)


def test_a_model_that_falls_back_reads_both_frames_in_planning_alone_and_changes_no_weight(tmp_path):
    batch = tiny_batch()
    model = model_with_camera(reader_config(start_head=True, readout=ReadoutConfig(fallback_peak=0.999))).eval()
    torch.nn.init.normal_(model.goal.reader.height[-1].weight, std=0.5)
    plain = model_with_camera(START_TINY).eval()
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal.reading
        alone = plain.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal.reading
        assert condition.log_weights.shape == (3, 2, 16, 16) and alone.log_weights.shape == (3, 16, 16)
        # the oldest frame's reading is the plain model's; the goal is the more peaked map's
        torch.testing.assert_close(condition.candidates[:, 0], alone.goal)
        torch.testing.assert_close(condition.log_weights[:, 0], alone.log_weights)
        peaks = condition.log_weights.flatten(2).max(-1).values
        start = peaks[:, 1] > peaks[:, 0]
        torch.testing.assert_close(condition.goal, torch.where(start[:, None], condition.candidates[:, 1],
                                                               condition.candidates[:, 0]))
        # the losses read as trained, in eval mode too (validation): the plain model's, exactly
        for key, value in plain.loss(batch, torch.Generator().manual_seed(0)).items():
            torch.testing.assert_close(model.loss(batch, torch.Generator().manual_seed(0))[key], value)
        assert model.falls_back  # and planning still falls back afterwards
        model.train()  # training reads the oldest frame alone, as the plain model does
        reading = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal.reading
        assert reading.log_weights.dim() == 3
    # a readout set at read time (--readout) reads the same weights the same way, and is saved with them
    plain.set_readout(ReadoutConfig(fallback_peak=0.999))
    model.eval()
    plans = [m.plan(batch["images"], batch["instruction"], batch["query_uv"],
                    generator=torch.Generator().manual_seed(0)) for m in (model, plain)]
    torch.testing.assert_close(*plans, atol=0, rtol=0)
    assert plain.config == model.config
    with pytest.raises(RoboFlow4DError, match="needs a reader trained with goal.reader.start_head=true"):
        model_with_camera(READER_TINY).set_readout(ReadoutConfig(fallback_peak=0.5))
    with pytest.raises(RoboFlow4DError, match="this model has no goal"):
        RoboFlow4D(GOAL_TINY.replace(goal=None)).set_readout(ReadoutConfig())


def test_the_start_frames_glimpse_head_is_trained_on_the_start_frame_alone_and_reads_its_height():
    plain = model_with_camera(READER_TINY)
    model = model_with_camera(START_TINY).train()
    own = {k for k in model.state_dict() if ".start_height." in k}
    assert own and set(model.state_dict()) - own == set(plain.state_dict())
    for key, value in plain.state_dict().items():  # the other weights start as they would without it
        torch.testing.assert_close(model.state_dict()[key], value)
    goal = model.goal
    torch.nn.init.normal_(goal.reader.start_height[-1].weight, std=0.5)
    batch = tiny_batch()
    losses = model.loss(batch, torch.Generator().manual_seed(0))
    # by hand: the start frame's glimpse at the goal's pixel
    target = _target(model, batch)
    camera = model.start_camera(3, (48, 48), None, target)
    pixel = goal.pixel(target, camera, model.position_mean, model.position_std)
    start = resize_images(batch["images"][:, -1], 32)
    height = goal.reader.glimpse_height(start, pixel[:, None], None, goal.reader.start_height)
    goal_z = batch["flow"][:, :, -1].mean(1)[:, 2]
    expect = (height[:, 0] - (goal_z - READER_TINY.goal.plane_z) / HEIGHT_SCALE).square()
    loss = goal.start_head_loss(start, target, pixel, None, model.position_mean, model.position_std)
    torch.testing.assert_close(loss, expect)
    torch.testing.assert_close(losses["goal_start_height"], expect.mean())
    # its loss reaches its own head alone
    model.zero_grad()
    loss.mean().backward()
    reached = {name for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached and all(".start_height." in name for name in reached)
    # planning reads the start frame's height with it, the oldest frame's with the reader's own
    model.eval()
    features, contexts = torch.randn(2, 2, 32, 16, 16), torch.randn(2, 3 * READER_TINY.dim)
    frames, camera = torch.rand(2, 2, 3, 32, 32), camera_pair(2)
    rest = (*camera, contexts, model.position_mean, model.position_std)
    with torch.no_grad():
        reading = read_oldest_or_start(goal.reader, features, frames, *rest)
        old = goal.reader(features[:, 1], frames[:, 1], *rest)
        new = goal.reader(features[:, 0], frames[:, 0], *rest, start_frame=True)
        other_head = goal.reader(features[:, 0], frames[:, 0], *rest)
    torch.testing.assert_close(reading.candidates, torch.stack([old.goal, new.goal], 1))
    assert (new.goal[:, 2] - other_head.goal[:, 2]).abs().min() > 1e-4


def test_the_start_frames_glimpse_head_is_trained_on_goal_views_too():
    model = model_with_camera(START_TINY).train()
    torch.nn.init.normal_(model.goal.reader.start_height[-1].weight, std=0.5)
    batch = tiny_batch()
    # a view that is the start frame itself, the marker where it is: the head's own start-frame loss, exactly
    start_view = {**_with_views(batch, torch.zeros(3, 3), [True] * 3), "view_image": batch["images"][:, -1].clone()}
    losses = model.loss(start_view, torch.Generator().manual_seed(0))
    torch.testing.assert_close(losses["view_start_height"], losses["goal_start_height"])
    # a view whose goal moved up: the head is asked for that height, and its loss reaches it alone
    target = model.normalise(batch["flow"][:, :, -1].mean(1))
    up = torch.tensor([[0.0, 0.0, 0.1]]).expand(3, 3)
    views = _view_losses(model, _with_views(batch, up, [True] * 3), target)
    still = _view_losses(model, _with_views(batch, torch.zeros(3, 3), [True] * 3), target)
    assert (views["view_start_height"] - still["view_start_height"]).abs() > 1e-4
    model.zero_grad()
    views["view_start_height"].backward()
    reached = {name for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached and all(".start_height." in name for name in reached)


def test_carry_views_train_the_start_frames_head_on_the_samples_whose_goal_follows_the_marker():
    model = model_with_camera(START_TINY).train()
    goal, stats = model.goal, (model.position_mean, model.position_std)
    torch.nn.init.normal_(goal.reader.start_height[-1].weight, std=0.5)
    batch = _with_views(tiny_batch(), torch.zeros(3, 3), [True, False, True])
    target = model.normalise(batch["flow"][:, :, -1].mean(1))
    camera = model.start_camera(3, (48, 48), None, target)

    def carry(views):
        return goal.start_view_loss(views, target, camera, *stats, None)

    # a carry view that is the start frame itself, the marker where it is: the start-frame loss of the
    # samples that follow the marker, averaged over them
    same = {**batch, "start_view_image": batch["images"][:, -1].clone(), "start_view_marker": batch["marker"].clone()}
    start = resize_images(batch["images"][:, -1], 32)
    errors = goal.start_head_loss(start, target, goal.pixel(target, camera, *stats), None, *stats)
    torch.testing.assert_close(carry(same), (errors[0] + errors[2]) / 2)
    # the sample whose goal stays (the reach's cube) adds nothing, wherever its view's marker is
    elsewhere = same["start_view_marker"].clone()
    elsewhere[1] += torch.tensor([0.05, 0.0, 0.1])
    torch.testing.assert_close(carry({**same, "start_view_marker": elsewhere}), carry(same))
    elsewhere[0] += torch.tensor([0.0, 0.0, 0.1])
    assert (carry({**same, "start_view_marker": elsewhere}) - carry(same)).abs() > 1e-4
    # it is one of the goal views' losses
    torch.testing.assert_close(_view_losses(model, same, target)["start_view_height"], carry(same))
    with pytest.raises(RoboFlow4DError, match="carry views train the start frame's glimpse head"):
        model_with_camera(READER_TINY).goal.start_view_loss(same, target, camera, *stats, None)


def test_a_saved_reader_is_read_another_way_by_readout_options_at_load_time(tmp_path):
    model_with_camera(START_TINY).save_pretrained(tmp_path / "reader")
    loaded = RoboFlow4D.from_pretrained(tmp_path / "reader", readout=["glimpse_spread=1.5", "fallback_peak=0.25"])
    assert loaded.config.goal.reader.readout == ReadoutConfig(glimpse_spread=1.5, fallback_peak=0.25)
    assert loaded.goal.reader.readout == loaded.config.goal.reader.readout and loaded.falls_back
    saved = RoboFlow4D.from_pretrained(tmp_path / "reader")
    assert saved.config.goal.reader.readout == ReadoutConfig()  # the folder is left as it was
    with pytest.raises(RoboFlow4DError, match="no such option; options here: fallback_peak, glimpse_spread"):
        RoboFlow4D.from_pretrained(tmp_path / "reader", readout=["peak=2"])
    model_with_camera(GOAL_TINY).save_pretrained(tmp_path / "pointer")
    with pytest.raises(RoboFlow4DError, match="--readout sets how a goal reader is read: .* has none"):
        RoboFlow4D.from_pretrained(tmp_path / "pointer", readout=["glimpse_spread=1.5"])


def test_snapped_plans_end_at_the_goal_the_model_reads_or_is_given_and_start_where_they_did():
    model = model_with_camera(READER_TINY).eval()
    batch = tiny_batch()
    images, instruction, uv = batch["images"], batch["instruction"], batch["query_uv"]

    def plan(**kwargs):
        return model.plan(images, instruction, uv, num_samples=2, generator=torch.Generator().manual_seed(0),
                          **kwargs)

    free, snapped = plan(), plan(snap=True)
    read = model.read_goal(images, instruction, uv)
    torch.testing.assert_close(snapped[:, :, :, -1].mean(2), read[:, None].expand(3, 2, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(snapped[:, :, :, 0], free[:, :, :, 0])  # where the points are now
    assert (free[:, :, :, -1].mean(2) - read[:, None]).norm(dim=-1).min() > 1e-3  # the FlowDiT alone ends elsewhere
    given = torch.tensor([[0.1, -0.1, 0.2]]).expand(3, 3)
    torch.testing.assert_close(plan(goal=given, snap=True)[:, :, :, -1].mean(2), given[:, None].expand(3, 2, 3),
                               atol=1e-5, rtol=0)
    with pytest.raises(RoboFlow4DError, match="snapping bends plans onto the goal a model reads: this model reads"):
        RoboFlow4D(READER_TINY.replace(goal=None)).plan(images, instruction, uv, snap=True)


def test_snapping_moves_each_keyframe_rigidly_and_leaves_a_plan_at_its_goal_unchanged():
    from roboflow4d.model.goal.module import snap_to_goal

    plans = torch.randn(2, 3, 5, 4, 3, generator=torch.Generator().manual_seed(0))
    goal = torch.tensor([[0.3, -0.1, 0.2], [0.0, 0.0, 0.5]])
    snapped = snap_to_goal(plans, goal)
    torch.testing.assert_close(snapped[:, :, :, -1].mean(2), goal[:, None].expand(2, 3, 3))
    centred = snapped - snapped.mean(2, keepdim=True)  # the points' layout about their centroid, per keyframe
    torch.testing.assert_close(centred, plans - plans.mean(2, keepdim=True))
    torch.testing.assert_close(snap_to_goal(snapped, goal), snapped)
