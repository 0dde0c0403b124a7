"""Ground-truth gripper tracks against the simulator's own images and poses."""

import numpy as np
import pytest

from roboflow4d.config import FilterConfig, TrackConfig
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.tracks import gripper_tracks, track_points
from roboflow4d.geometry import pixel_index, project

pytestmark = pytest.mark.sim


def _all_mesh_points(ep):
    links, per_link = ep.mesh_points.shape[:2]
    return np.repeat(np.arange(links), per_link), ep.mesh_points.reshape(-1, 3)


def test_projected_points_that_the_depth_sees_fall_inside_the_gripper_mask(pick_demos):
    ep = read_episode(episode_files(pick_demos)[0])
    points = track_points(ep, *_all_mesh_points(ep))
    uv, z = project(points, ep.frames["intrinsic"], ep.frames["extrinsic"])
    rows, cols, inside = pixel_index(uv, 128, 128)
    t = np.arange(len(points))[:, None]
    seen = inside & (np.abs(ep.depth_m[t, rows, cols] - z) < 0.01)  # geometry only: no segmentation used
    on_mask = np.isin(ep.frames["segmentation"][t, rows, cols], ep.gripper_seg_ids)
    assert seen.sum() > 1000
    assert on_mask[seen].mean() >= 0.95


def test_hand_points_move_rigidly_with_the_tcp(pick_demos):
    ep = read_episode(episode_files(pick_demos)[0])
    link_index, local = _all_mesh_points(ep)
    hand = link_index == ep.links.index("panda_hand")
    points = track_points(ep, link_index[hand], local[hand])  # (T+1, P, 3)
    # the TCP pose as the agent reports it (proprio), independent of the stored link poses
    tcp = ep.frames["tcp_pose"]
    w, x, y, z = tcp[:, 3:].T
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)
    in_tcp = np.einsum("tji,tpj->tpi", rot, points - tcp[:, None, :3])
    assert np.abs(in_tcp - in_tcp[:1]).max() < 1e-4
    assert np.linalg.norm(points[-1] - points[0], axis=-1).min() > 0.05  # and they did move


@pytest.mark.parametrize("method", ["mask", "mesh"])
def test_chosen_points_lie_on_the_gripper(pick_demos, method):
    ep = read_episode(episode_files(pick_demos)[0])
    tracks = gripper_tracks(ep, 32, TrackConfig(method=method), FilterConfig())
    assert tracks.source == method
    assert tracks.points.shape == (ep.num_steps + 1, 32, 3)
    tcp = ep.frames["tcp_pose"][:, None, :3]
    assert np.linalg.norm(tracks.points - tcp, axis=-1).max() < 0.2  # the Panda hand spans ~20 cm around the TCP
    if method == "mask":  # sampled in the first frame's mask: all visible there
        assert tracks.visibility[0].mean() == 1.0
    assert 0.05 < tracks.visibility.mean() <= 1.0
    assert tracks.filter_counts == {"static": 0, "outlier": 0, "jump": 0}


def test_invisible_gripper_falls_back_to_mesh_points_with_zero_visibility(pick_demos):
    ep = read_episode(episode_files(pick_demos)[0])
    ep.frames["segmentation"] = np.zeros_like(ep.frames["segmentation"])  # the camera sees no gripper
    tracks = gripper_tracks(ep, 16, TrackConfig(method="mask"), FilterConfig())
    assert tracks.source == "mesh_fallback"
    assert tracks.visibility.max() == 0.0
    exact = track_points(ep, tracks.link_index, tracks.local)
    np.testing.assert_allclose(tracks.points, exact, atol=1e-6)


def test_points_chosen_in_a_later_frame_are_all_seen_there_and_frame_zero_is_the_default(pick_demos):
    ep = read_episode(episode_files(pick_demos)[0])
    config = TrackConfig(method="mask")
    default = gripper_tracks(ep, 32, config, FilterConfig())
    np.testing.assert_array_equal(gripper_tracks(ep, 32, config, FilterConfig(), frame=0).points, default.points)
    seen_later = default.visibility.mean(1)
    t = int(np.argmin(seen_later[: ep.num_steps // 2 + 1] + (np.arange(ep.num_steps // 2 + 1) == 0)))
    assert seen_later[t] < 1.0  # the first frame's points are not all seen at frame t...
    later = gripper_tracks(ep, 32, config, FilterConfig(), frame=t)
    assert later.source == "mask"
    assert later.visibility[t].mean() == 1.0  # ...points chosen at frame t are
    np.testing.assert_allclose(later.points, track_points(ep, later.link_index, later.local), atol=1e-6)


def test_a_frame_with_fewer_gripper_pixels_than_points_falls_back_to_the_mesh(pick_demos):
    ep = read_episode(episode_files(pick_demos)[0])
    seg = ep.frames["segmentation"]
    keep = np.zeros_like(seg[0], dtype=bool)
    rows, cols = np.nonzero(np.isin(seg[0], ep.link_seg_ids) & (ep.depth_m[0] > 0))
    keep[rows[:25], cols[:25]] = True  # 25 gripper pixels: above min_mask_pixels (20), below 32 points
    seg[0] = np.where(keep, seg[0], 0)
    assert gripper_tracks(ep, 32, TrackConfig(method="mask"), FilterConfig()).source == "mesh_fallback"
    assert gripper_tracks(ep, 16, TrackConfig(method="mask"), FilterConfig()).source == "mask"
