"""Table keypoints, the lift to the table plane, and the goal read from them by a pointer (model/goal/)."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from tiny import EXTRINSIC, GOAL_TINY, INTRINSIC, TINY, camera_pair, model_with_camera, open_gates, tiny_batch

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import project
from roboflow4d.model.config import ModelConfig
from roboflow4d.model.flow_space import normalised_intrinsic
from roboflow4d.model.goal.config import GoalConfig
from roboflow4d.model.goal.keypoints import (
    BANDS,
    COORD_BOUND,
    MAX_RAY_DEPTH,
    MIN_RAY_DEPTH,
    GivenGoal,
    expected_pixel,
    heatmap_weights,
    lift_to_plane,
    shown_goal,
)
from roboflow4d.model.goal.module import GoalDraw
from roboflow4d.model.layers import fourier_features
from roboflow4d.model.planning import plan_from_files
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.model.summary import parameter_table
from roboflow4d.model.train import TrainConfig, train_flow


def spatial_soft_argmax(heatmaps, temperature):
    return expected_pixel(heatmap_weights(heatmaps, temperature))


def test_soft_argmax_of_a_sharp_peak_is_that_pixels_centre_and_of_a_flat_map_the_image_centre():
    heatmaps = torch.zeros(1, 2, 8, 16)
    heatmaps[0, 0, 3, 5] = 50.0  # row 3, column 5 of a 16-wide, 8-high map
    uv = spatial_soft_argmax(heatmaps, torch.ones(2))
    torch.testing.assert_close(uv[0, 0], torch.tensor([5.5 / 16, 3.5 / 8]), atol=1e-6, rtol=0)
    torch.testing.assert_close(uv[0, 1], torch.tensor([0.5, 0.5]), atol=1e-6, rtol=0)
    # a higher temperature flattens the same peak toward the centre
    warm = spatial_soft_argmax(heatmaps, torch.full((2,), 20.0))
    assert abs(warm[0, 0, 0] - 0.5) < abs(uv[0, 0, 0] - 0.5)


def test_lifting_projected_table_points_recovers_them():
    g = np.random.default_rng(0)
    points = np.concatenate([g.uniform(-0.2, 0.2, (7, 2)), np.full((7, 1), 0.02)], axis=1).astype(np.float32)
    uv, z = project(points, INTRINSIC, EXTRINSIC)
    assert np.all(z > 0)
    fractions = torch.from_numpy(uv / np.array([128, 96], np.float32))[None]  # width, height
    lifted = lift_to_plane(fractions, *camera_pair(1), plane_z=0.02)
    np.testing.assert_allclose(lifted[0].numpy(), points, atol=1e-5)
    # the same pixels on a higher plane: nearer the camera on the same rays
    higher = lift_to_plane(fractions, *camera_pair(1), plane_z=0.1)
    torch.testing.assert_close(higher[..., 2], torch.full((1, 7), 0.1), atol=1e-5, rtol=0)
    _, z_high = project(higher[0].numpy(), INTRINSIC, EXTRINSIC)
    assert np.all(z_high < z)


def test_rays_that_miss_the_plane_stop_at_the_depth_bounds():
    # a camera at z = 1 looking along +x (horizontal): its image's upper half looks above the horizon
    extrinsic = torch.tensor([[[0.0, -1, 0, 0], [0, 0, -1, 1], [1, 0, 0, 0]]])
    k = torch.tensor([[[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]])
    points = lift_to_plane(torch.tensor([[[0.5, 0.1], [0.5, 0.9]]]), k, extrinsic, plane_z=0.0)
    depth = points[0, :, 0]  # along the optical axis, +x
    torch.testing.assert_close(depth[0], torch.tensor(MIN_RAY_DEPTH))  # above the horizon: behind the camera
    torch.testing.assert_close(points[0, 1, 2], torch.tensor(0.0), atol=1e-6, rtol=0)  # below: on the plane
    assert MIN_RAY_DEPTH < depth[1] < MAX_RAY_DEPTH


def test_a_keypoint_model_puts_its_keypoints_on_the_plane_and_uses_the_camera(tmp_path):
    model = open_gates(model_with_camera(GOAL_TINY))
    batch = tiny_batch()
    memory = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).memory
    assert memory.shape == (3, 4 + 16 + 3 + 1, 32)  # context, the 4 x 4 patches, the 3 keypoints, the goal
    points, uv = model.locate_keypoints(batch["images"])
    assert points.shape == (3, 3, 3) and uv.shape == (3, 3, 2)
    torch.testing.assert_close(points[..., 2], torch.full((3, 3), 0.02), atol=1e-5, rtol=0)
    assert torch.all((uv > 0) & (uv < 48))  # expected pixels lie inside the 48 x 48 input
    # its pixels, projected from its points with the training camera, agree
    pixel_k = INTRINSIC * np.array([48 / 128, 48 / 96, 1.0], np.float32)[:, None]
    reprojected, _ = project(points.numpy().reshape(-1, 3), pixel_k, EXTRINSIC)
    np.testing.assert_allclose(reprojected, uv.numpy().reshape(-1, 2), atol=1e-3)

    def plan(m, **kwargs):
        return m.plan(batch["images"], batch["instruction"], batch["query_uv"],
                      generator=torch.Generator().manual_seed(2), **kwargs)

    a = plan(model)
    pixel_k = torch.from_numpy(pixel_k)
    same = plan(model, camera=(pixel_k.expand(3, 3, 3), torch.from_numpy(EXTRINSIC).expand(3, 3, 4)))
    torch.testing.assert_close(same, a, atol=1e-5, rtol=0)
    moved = torch.from_numpy(EXTRINSIC).clone()
    moved[:, 3] += torch.tensor([0.05, 0.0, 0.0])
    assert not torch.allclose(plan(model, camera=(pixel_k.expand(3, 3, 3), moved.expand(3, 3, 4))), a, atol=1e-4)
    model.save_pretrained(tmp_path / "m")
    loaded = RoboFlow4D.from_pretrained(tmp_path / "m")
    torch.testing.assert_close(plan(loaded), a, atol=0, rtol=0)
    assert ("goal: table keypoints", sum(p.numel() for p in model.goal.keypoints.parameters())) in \
        parameter_table(model)
    assert ModelConfig(goal=GoalConfig()).uses_camera and not ModelConfig().uses_camera
    with pytest.raises(RoboFlow4DError, match="no keypoints"):
        RoboFlow4D(TINY).locate_keypoints(batch["images"])


def test_the_goal_from_the_keypoints_is_the_keypoint_pointed_at_and_is_trained_through_them(tmp_path):
    model = model_with_camera(GOAL_TINY)
    batch = tiny_batch()
    # the keypoint net sees the start frame at keypoint_image_size, whatever the input size
    seen = []
    hook = model.goal.keypoints.net[0].register_forward_hook(lambda _m, inputs, _o: seen.append(inputs[0].shape))
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    hook.remove()
    assert seen == [(3, 3, 32, 32)] and batch["images"].shape[-1] == 48
    assert condition.memory.shape == (3, 4 + 16 + 3 + 1, 32)  # + the goal's token
    # point hard at keypoint 1 with no offset: the goal is that keypoint's normalised position
    last = model.goal.pointer.pointer[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 60.0, 0.0, 0.0, 0.0, 0.0]))
    frame = model.goal.frames(batch["images"])
    start_camera = model.start_camera(3, (48, 48), None, frame)
    position = model.goal.keypoints(frame, *start_camera, model.position_mean, model.position_std).position
    condition = model.encode(batch["images"], batch["instruction"], batch["query_uv"])
    torch.testing.assert_close(condition.goal.reading.goal, position[:, 1], atol=1e-6, rtol=0)
    losses = model.train().loss(batch, torch.Generator().manual_seed(0))
    target = (batch["flow"][:, :, -1].mean(1) - model.position_mean) / model.position_std
    torch.testing.assert_close(losses["goal"], (position[:, 1] - target).square().sum(-1).mean())
    # the DiT's zero gates hide the keypoints from the diffusion loss; the goal loss reaches them
    losses["diff"].backward(retain_graph=True)
    grad = model.goal.keypoints.net[0].weight.grad
    assert grad is None or grad.abs().sum() == 0
    losses["goal"].backward()
    assert model.goal.keypoints.net[0].weight.grad.abs().sum() > 0
    # rebuilt exactly, and the goal's module is counted
    model.eval().save_pretrained(tmp_path / "m")
    loaded = RoboFlow4D.from_pretrained(tmp_path / "m")
    again = loaded.encode(batch["images"], batch["instruction"], batch["query_uv"])
    torch.testing.assert_close(again.goal.reading.goal, condition.goal.reading.goal, atol=0, rtol=0)
    assert ("goal: pointer", sum(p.numel() for p in model.goal.pointer.parameters())) in parameter_table(model)


def test_a_plan_can_be_given_its_goal_and_given_its_own_reading_it_is_unchanged():
    model = open_gates(model_with_camera(GOAL_TINY))
    batch = tiny_batch()
    images, instruction, uv = batch["images"], batch["instruction"], batch["query_uv"]

    def plan(goal=None):
        return model.plan(images, instruction, uv, generator=torch.Generator().manual_seed(0), goal=goal)

    read = model.read_goal(images, instruction, uv)
    torch.testing.assert_close(plan(read), plan(), atol=1e-5, rtol=0)
    elsewhere = read + torch.tensor([0.2, -0.1, 0.1])
    assert (plan(elsewhere) - plan()).abs().max() > 1e-3
    # the reading stays the model's own; only what the FlowDiT is given changes, sample by sample
    given = model.encode(images, instruction, uv, goal=elsewhere)
    torch.testing.assert_close(model.denormalise(given.goal.reading.goal), read, atol=1e-5, rtol=0)
    own = model.encode(images, instruction, uv)
    partly = elsewhere.clone()
    partly[1] = float("nan")  # sample 1 keeps the goal it reads
    mixed = model.encode(images, instruction, uv, draw=GoalDraw(model.normalise(partly), None, None))
    torch.testing.assert_close(mixed.memory[1], own.memory[1])
    torch.testing.assert_close(mixed.memory[[0, 2]], given.memory[[0, 2]])
    with pytest.raises(RoboFlow4DError, match="its config has no goal"):
        RoboFlow4D(TINY).plan(images, instruction, uv, goal=read)


def test_roboflow4d_plan_takes_a_goal_and_refuses_a_malformed_one(tmp_path, capsys):
    from PIL import Image

    from roboflow4d.cli import main

    model = open_gates(model_with_camera(GOAL_TINY))
    model.save_pretrained(tmp_path / "m")
    batch = tiny_batch()
    for i, frame in enumerate(batch["images"][0]):
        Image.fromarray((frame.permute(1, 2, 0).numpy() * 255).astype(np.uint8)).save(tmp_path / f"f{i}.png")
    args = ["plan", "--model", str(tmp_path / "m"), "--image", str(tmp_path / "f1.png"), "--history",
            str(tmp_path / "f0.png"), "--instruction", "pick up the cube", "--out", str(tmp_path / "p.json")]
    plans = {}
    for goal in (None, ["0.1", "-0.1", "0.2"]):
        assert main([*args, *(["--goal", *goal] if goal else [])]) == 0
        plans[goal is None] = json.loads((tmp_path / "p.json").read_text())
    assert plans[False]["goal"] == pytest.approx([0.1, -0.1, 0.2]) and plans[True]["goal"] is None
    assert np.abs(np.array(plans[False]["flow"]) - np.array(plans[True]["flow"])).max() > 1e-3
    with pytest.raises(RoboFlow4DError, match="a goal is three numbers"):
        plan_from_files(tmp_path / "m", tmp_path / "f1.png", "pick up the cube", goal=[0.1, 0.2])


def test_teacher_forcing_gives_the_flowdit_the_true_goal_while_the_goal_loss_trains_the_reading():
    batch = tiny_batch()
    target = (batch["flow"][:, :, -1].mean(1) - torch.tensor([0.0, 0.0, 0.05])) / torch.tensor([0.1, 0.1, 0.05])
    seen = {}
    for forcing in (0.0, 1.0):
        config = GOAL_TINY.replace(goal=dataclasses.replace(GOAL_TINY.goal, teacher_forcing=forcing))
        model = model_with_camera(config).train()
        hook = model.goal.pointer.embed.register_forward_hook(lambda _m, i, _o, f=forcing: seen.update({f: i[0]}))
        losses = model.loss(batch, torch.Generator().manual_seed(0))
        hook.remove()
        seen[forcing, "goal"] = losses["goal"]
    torch.testing.assert_close(seen[1.0], fourier_features(target / COORD_BOUND, BANDS))
    assert (seen[0.0] - seen[1.0]).abs().max() > 1e-3  # without it, the goal read
    torch.testing.assert_close(seen[1.0, "goal"], seen[0.0, "goal"])  # the goal loss is the reading's
    with pytest.raises(RoboFlow4DError, match=r"teacher_forcing must be in \[0, 1\]"):
        GoalConfig(teacher_forcing=1.5)


def test_a_given_goal_moves_toward_the_goal_read_by_its_share_of_the_readings_error():
    read = torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, 0.5], [-1.0, 0.0, 1.0]], requires_grad=True)
    true = torch.tensor([[0.0, 0.0, 0.0], [float("nan")] * 3, [1.0, 1.0, 1.0]])
    shown = shown_goal(read, GivenGoal(true, torch.tensor([0.25, 0.7, 0.0])))
    torch.testing.assert_close(shown[0], torch.tensor([0.25, 0.5, 0.75]))  # a quarter of the way to the read
    torch.testing.assert_close(shown[1], read[1].detach())  # a row of NaN: the goal read
    torch.testing.assert_close(shown[2], true[2])  # share 0: the true goal
    shown.sum().backward()
    torch.testing.assert_close(read.grad, torch.tensor([[0.0] * 3, [1.0] * 3, [0.0] * 3]))  # only the read row
    torch.testing.assert_close(shown_goal(read, true), torch.where(true.isnan(), read, true))
    assert shown_goal(read, None) is read


def test_teacher_error_shows_the_flowdit_goals_between_the_true_and_the_read_and_is_refused_alone():
    batch = tiny_batch()
    seen = {}
    for error in (0.0, 1.0):
        goal = dataclasses.replace(GOAL_TINY.goal, teacher_forcing=1.0, teacher_error=error)
        torch.manual_seed(0)
        model = model_with_camera(GOAL_TINY.replace(goal=goal)).train()
        hook = model.goal.pointer.embed.register_forward_hook(lambda _m, i, _o, e=error: seen.update({e: i[0]}))
        goals = model.goal.pointer.register_forward_hook(lambda _m, _i, o, e=error: seen.update({(e, "read"): o.goal}))
        model.loss(batch, torch.Generator().manual_seed(0))
        hook.remove()
        goals.remove()
    read = seen[0.0, "read"]
    torch.testing.assert_close(seen[1.0, "read"], read)  # the reading is the same
    true = seen[0.0]  # forced without the error: the true goal's features
    assert (seen[1.0] - true).abs().max() > 1e-3
    # each shown goal lies between the true and the read: its features are those of some point true + s (read - true)
    target = (batch["flow"][:, :, -1].mean(1) - torch.tensor([0.0, 0.0, 0.05])) / torch.tensor([0.1, 0.1, 0.05])
    shown = seen[1.0][:, :3] * COORD_BOUND  # fourier_features starts with the coordinates themselves
    step = (shown - target) / (read - target)
    assert torch.all(step > -1e-4) and torch.all(step < 1 + 1e-4)
    torch.testing.assert_close(step, step[:, :1].expand_as(step), atol=1e-4, rtol=0)  # one share per sample
    with pytest.raises(RoboFlow4DError, match="teacher_error must be >= 0"):
        GoalConfig(teacher_error=-0.5, teacher_forcing=1.0)
    with pytest.raises(RoboFlow4DError, match="moves the goals teacher_forcing gives"):
        GoalConfig(teacher_error=1.0)


def test_read_goal_gives_the_keypoint_goal_in_metres_and_is_refused_without_one():
    model = model_with_camera(GOAL_TINY).eval()
    batch = tiny_batch()
    goal = model.read_goal(batch["images"], batch["instruction"], batch["query_uv"])
    normalised = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).goal.reading.goal
    torch.testing.assert_close(goal, normalised * model.position_std + model.position_mean)
    with pytest.raises(RoboFlow4DError, match="reads no goal"):
        RoboFlow4D(TINY).read_goal(batch["images"], batch["instruction"], batch["query_uv"])


def test_keypoint_heights_lift_each_keypoint_to_its_own_height_along_the_same_ray():
    model = model_with_camera(GOAL_TINY.replace(goal=dataclasses.replace(GOAL_TINY.goal, keypoint_heights=True)))
    model.eval()
    batch = tiny_batch()
    flat, flat_uv = model.locate_keypoints(batch["images"])
    torch.testing.assert_close(flat[..., 2], torch.full((3, 3), 0.02), atol=1e-5, rtol=0)  # they start on the plane
    last = model.goal.keypoints.net[-1]
    with torch.no_grad():
        last.bias[3:] = torch.tensor([0.0, 1.0, 2.5])  # height maps of 0, 1 and 2.5 everywhere
    raised, raised_uv = model.locate_keypoints(batch["images"])
    torch.testing.assert_close(raised[..., 2], torch.tensor([0.02, 0.12, 0.27]).expand(3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(raised_uv, flat_uv)  # the same pixels: along the same rays
    pixel_k = INTRINSIC * np.array([48 / 128, 48 / 96, 1.0], np.float32)[:, None]
    reprojected, _ = project(raised.numpy().reshape(-1, 3), pixel_k, EXTRINSIC)
    np.testing.assert_allclose(reprojected, raised_uv.numpy().reshape(-1, 2), atol=1e-3)


def test_keypoint_glimpses_lift_along_the_same_rays_and_read_only_the_pixels_around_each_keypoint():
    model = model_with_camera(GOAL_TINY.replace(goal=dataclasses.replace(GOAL_TINY.goal, glimpse=5))).eval()
    batch = tiny_batch()
    flat, flat_uv = model.locate_keypoints(batch["images"])
    torch.testing.assert_close(flat[..., 2], torch.full((3, 3), 0.02), atol=1e-5, rtol=0)  # they start on the plane
    with torch.no_grad():
        model.goal.keypoints.glimpse[-1].bias.fill_(1.5)
    raised, raised_uv = model.locate_keypoints(batch["images"])
    torch.testing.assert_close(raised[..., 2], torch.full((3, 3), 0.17), atol=1e-5, rtol=0)
    torch.testing.assert_close(raised_uv, flat_uv)

    net = model.goal.keypoints
    torch.nn.init.normal_(net.glimpse[-1].weight)
    frame = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    uv = torch.tensor([[[0.25, 0.25], [0.75, 0.5]]], requires_grad=True)  # pixels (8, 8) and (24, 16)
    height = net.glimpse_height(frame, uv)
    changed = frame.clone()
    changed[..., 20:, :6] = 0.0  # outside both 5x5 glimpses
    torch.testing.assert_close(net.glimpse_height(changed, uv), height)
    changed[..., 16, 24] = 1.0 - changed[..., 16, 24]  # inside the second one only
    moved = net.glimpse_height(changed, uv)
    assert moved[0, 0] == height[0, 0] and moved[0, 1] != height[0, 1]
    height.sum().backward()
    assert uv.grad is None or not uv.grad.any()  # the glimpse reads the keypoint's pixel, it does not move it
    with pytest.raises(RoboFlow4DError, match="image_size and glimpse >= 0"):
        GoalConfig(glimpse=-1)


def test_the_error_breakdown_measures_how_far_into_its_atomic_task_each_sample_starts():
    from script_loader import load_script

    script = load_script("flow_error_breakdown")
    # episode 3, task 0 from (0, 0, 0) to (0.2, 0, 0), its samples out of order; task 1 from there up to z = 0.1
    episodes = np.array([3, 3, 3, 3, 3])
    segments = np.array([0, 0, 0, 1, 1])
    start_t = np.array([4, 0, 2, 6, 8])
    starts = np.array([[0.15, 0, 0], [0, 0, 0], [0.05, 0, 0], [0.2, 0, 0], [0.2, 0, 0.05]])
    ends = np.array([[0.2, 0, 0]] * 3 + [[0.2, 0, 0.1]] * 2)
    progress = script.task_progress(episodes, segments, start_t, starts, ends)
    np.testing.assert_allclose(progress, [0.75, 0.0, 0.25, 0.0, 0.5], atol=1e-12)


def test_the_error_breakdown_measures_the_nearest_keypoint_in_the_table_plane():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "scripts" / "flow_error_breakdown.py"
    spec = importlib.util.spec_from_file_location("flow_error_breakdown", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    goals = np.array([[0.0, 0.0, 0.5], [1.0, 0.0, 0.0]])
    points = np.array([[[0.3, 0.4, 0.0], [0.0, 0.1, 0.02]],  # nearest 0.1 (height does not count)
                       [[1.0, 0.2, 0.02], [5.0, 5.0, 0.02]]])  # nearest 0.2
    nearest = script._nearest_keypoint(points, goals)
    np.testing.assert_allclose(nearest["keypoint_to_goal_xy_m"], [0.1, 0.2], atol=1e-12)
    # another scene's keypoints: sample 0 gets sample 1's and the other way round
    np.testing.assert_allclose(nearest["other_scene_keypoint_to_goal_xy_m"], [np.hypot(1.0, 0.2), np.hypot(0.7, 0.4)],
                               atol=1e-12)
    np.testing.assert_allclose(nearest["each"], [[0.5, 0.1], [0.2, np.hypot(4.0, 5.0)]], atol=1e-12)
    # in 3D the height counts: sample 0's second keypoint is 0.1 off in y and 0.48 below the goal
    np.testing.assert_allclose(nearest["keypoint_to_goal_3d_m"], [np.hypot(0.1, 0.48), np.hypot(0.2, 0.02)],
                               atol=1e-12)



@pytest.mark.sim
def test_training_with_keypoints_takes_the_flow_files_camera(push_flows, tmp_path):
    config = TrainConfig(steps=2, batch_size=4, warmup=1, save_every=2, eval_every=2, log_every=1)
    folder = train_flow(push_flows, tmp_path / "run", GOAL_TINY, config, progress=False)
    model = RoboFlow4D.from_pretrained(folder)
    dataset = FlowDataset(push_flows, "train")
    import h5py

    with h5py.File(push_flows) as f:
        intrinsic, extrinsic = f["episodes/0/intrinsic"][0], f["episodes/0/extrinsic"][0]
        hw = f["episodes/0/rgb"].shape[1:3]
    torch.testing.assert_close(model.camera_intrinsic, normalised_intrinsic(torch.from_numpy(intrinsic), hw))
    torch.testing.assert_close(model.camera_extrinsic, torch.from_numpy(extrinsic))
    item = dataset[0]
    points, _ = model.locate_keypoints(item["images"][None])
    assert points.shape == (1, 3, 3)
    torch.testing.assert_close(points[..., 2], torch.full((1, 3), 0.02), atol=1e-5, rtol=0)


def test_a_goal_is_checked_where_it_is_configured():
    with pytest.raises(RoboFlow4DError, match="a goal .* needs flow_space 'world'"):
        ModelConfig(goal=GoalConfig(), flow_space="camera")
    with pytest.raises(RoboFlow4DError, match="goal keypoints must be >= 1"):
        GoalConfig(keypoints=0)
    with pytest.raises(RoboFlow4DError, match="lambda_goal must be > 0"):
        GoalConfig(lambda_goal=0.0)
