"""Camera-space flows: the maps to and from the world, the training camera, and camera-space models."""

import shutil

import h5py
import numpy as np
import pytest
import torch
from tiny import EXTRINSIC, INTRINSIC, TINY, camera_pair, tiny_batch

from roboflow4d.data.dataset import FlowDataset
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import project
from roboflow4d.model.config import ModelConfig, preset
from roboflow4d.model.flow_space import camera_space_to_world, world_to_camera_space
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.model.train import camera_space_statistics, training_camera


def _flows(b=2, n=5, k=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, k, 3, generator=g) * 0.05 + torch.tensor([0.05, 0.0, 0.1])

CAMERA_TINY = TINY.replace(flow_space="camera", patch_memory=True)


def test_camera_space_agrees_with_the_pinhole_projection_and_inverts_exactly():
    flow = _flows()
    reference = torch.rand(2, 5, 2, generator=torch.Generator().manual_seed(1))
    x = world_to_camera_space(flow, reference, *camera_pair(2))
    uv, z = project(flow.numpy().reshape(-1, 3), INTRINSIC, EXTRINSIC)
    fractions = uv / np.array([128, 96])  # width, height
    np.testing.assert_allclose((x[..., :2] + reference[:, :, None]).reshape(-1, 2).numpy(), fractions, atol=1e-5)
    np.testing.assert_allclose(x[..., 2].exp().reshape(-1).numpy(), z, rtol=1e-5)
    torch.testing.assert_close(camera_space_to_world(x, reference, *camera_pair(2)), flow, atol=1e-6, rtol=0)


def test_a_zero_pixel_offset_puts_the_point_on_its_reference_ray():
    reference = torch.tensor([[[0.25, 0.75]]])
    x = torch.tensor([[[[0.0, 0.0, float(np.log(0.6))]]]])
    world = camera_space_to_world(x, reference, *camera_pair(1))
    uv, z = project(world.numpy().reshape(-1, 3), INTRINSIC, EXTRINSIC)
    np.testing.assert_allclose(uv[0], [32.0, 72.0], atol=1e-4)
    np.testing.assert_allclose(z, [0.6], rtol=1e-6)


def test_flow_space_is_checked():
    with pytest.raises(RoboFlow4DError, match="flow_space must be one of world, camera"):
        ModelConfig(flow_space="image")
    tiny, paper = preset("cpu-tiny"), preset("paper")
    assert tiny.flow_space == paper.flow_space == "world" and tiny.patch_memory and not paper.patch_memory


def test_a_camera_space_model_maps_flows_both_ways_and_takes_an_explicit_camera(tmp_path):
    torch.manual_seed(0)
    model = RoboFlow4D(CAMERA_TINY)
    k, e = camera_pair(1)
    model.set_camera(k[0], e[0], torch.tensor([0.5, 0.4]))
    model.set_statistics(torch.tensor([0.0, 0.05, -0.6]), torch.tensor([0.03, 0.05, 0.1]))
    batch = tiny_batch()
    batch["flow"] = _flows(3, 6, 5)
    memory = model.encode(batch["images"], batch["instruction"], batch["query_uv"]).memory
    assert memory.shape == (3, 4 + 16, 32)  # 4 context tokens + the 4 x 4 patches of the 32 px start frame
    hw = tuple(batch["images"].shape[-2:])  # 48 x 48
    query, has = model._query_points(batch["query_uv"], torch.tensor([True, False, True]), 3, "cpu")
    frame = model.flow_frame(query, has, hw)
    torch.testing.assert_close(frame[0][1], model.reference_uv.expand(6, 2))  # no points: the mean start pixel
    torch.testing.assert_close(frame[0][0], batch["query_uv"][0] / 48)
    back = model.denormalise(model.normalise(batch["flow"], frame), frame)
    torch.testing.assert_close(back, batch["flow"], atol=1e-6, rtol=0)
    # the training camera given explicitly, in pixels of the 48 x 48 input, plans the same
    pixel_k = k[0] * torch.tensor([48.0, 48.0, 1.0])[:, None]
    model.eval()

    def plan(m, **kwargs):
        return m.plan(batch["images"], batch["instruction"], batch["query_uv"],
                      generator=torch.Generator().manual_seed(2), **kwargs)

    a = plan(model)
    b = plan(model, camera=(pixel_k.expand(3, 3, 3), e.expand(3, 3, 4)))
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    with pytest.raises(RoboFlow4DError, match=r"intrinsics \(3, 3, 3\) and extrinsics \(3, 3, 4\)"):
        plan(model, camera=(pixel_k, e[0]))
    # the camera is part of the saved model
    model.save_pretrained(tmp_path / "m")
    loaded = RoboFlow4D.from_pretrained(tmp_path / "m")
    torch.testing.assert_close(loaded.camera_intrinsic, model.camera_intrinsic, atol=0, rtol=0)
    torch.testing.assert_close(plan(loaded), a, atol=0, rtol=0)


def test_set_camera_is_refused_in_world_space():
    with pytest.raises(RoboFlow4DError, match="flow_space 'camera'"):
        RoboFlow4D(TINY).set_camera(torch.eye(3), torch.eye(3, 4), torch.zeros(2))


def test_start_keyframe_of_real_flows_sits_on_the_query_pixels(push_flows):
    stats = camera_space_statistics(FlowDataset(push_flows, "train"))
    with h5py.File(push_flows) as f:
        flow, query = torch.from_numpy(f["flow"][:50]), torch.from_numpy(f["query_uv"][:50])
        hw = f["episodes/0/rgb"].shape[1:3]
    reference = query / torch.tensor([hw[1], hw[0]])
    x = world_to_camera_space(flow, reference, stats["intrinsic"].expand(50, 3, 3),
                              stats["extrinsic"].expand(50, 3, 4))
    assert x[:, :, 0, :2].abs().max() < 1e-4  # the start pixels are the query points
    assert torch.all(stats["std"] > 0) and 0.2 < stats["mean"][2].exp() < 2.0  # depths of a table-top camera, m


def test_a_moving_camera_is_refused_for_camera_space(push_flows, tmp_path):
    moved = tmp_path / "moved.h5"
    shutil.copy(push_flows, moved)
    with h5py.File(moved, "r+") as f:
        extrinsic = f["episodes/0/extrinsic"]
        values = extrinsic[()]
        values[-1, 0, 3] += 0.05
        extrinsic[...] = values
    dataset = FlowDataset(moved, "all")
    with pytest.raises(RoboFlow4DError, match="the camera moves between frames.*--set flow_space=world"):
        training_camera(dataset)


def test_patch_memory_tokens_carry_their_patch_centres_row_major():
    from roboflow4d.model.encoders import PatchMemory
    from roboflow4d.model.layers import fourier_features

    torch.manual_seed(0)
    memory = PatchMemory(CAMERA_TINY)
    grid = torch.zeros(1, 32, 2, 3)  # h = 2 rows, w = 3 columns
    tokens = memory(grid)
    row, col = 1, 2
    centre = torch.tensor([(col + 0.5) / 3 * 2 - 1, (row + 0.5) / 2 * 2 - 1])  # (x, y) like the query points
    expected = memory.position(fourier_features(centre, memory.bands))
    torch.testing.assert_close(tokens[0, row * 3 + col], expected)
    grid[0, :, row, col] = 1.0  # the patch feature itself is added to the same token
    torch.testing.assert_close(memory(grid)[0, row * 3 + col], expected + 1.0)


def test_the_loop_planner_gives_a_camera_space_model_its_frame_camera(monkeypatch):
    from roboflow4d.loop.adapters import WorldModelPlanner

    frame = {"rgb": np.zeros((32, 32, 3), np.uint8), "intrinsic": INTRINSIC, "extrinsic": EXTRINSIC}
    for config, uses_camera in ((CAMERA_TINY, True), (TINY, False)):
        planner = WorldModelPlanner(RoboFlow4D(config), "push", np.array([1]))
        monkeypatch.setattr(planner, "query_points", lambda frame: None)
        request = planner.request([frame])
        if uses_camera:
            np.testing.assert_array_equal(request.extrinsic, EXTRINSIC)
            np.testing.assert_array_equal(request.intrinsic, INTRINSIC)
        else:  # world space: the model's training camera
            assert request.intrinsic is None and request.extrinsic is None
