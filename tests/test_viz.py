"""Rollout pictures: plans land where the camera sees them; GIFs and strips are written whole."""

import numpy as np

from roboflow4d.viz.rollout import draw_plan, gif_strip, save_gif


def _camera():
    intrinsic = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    extrinsic = np.hstack([np.eye(3), [[0], [0], [1.0]]])  # the world origin 1 m in front of the camera
    return intrinsic, extrinsic


def test_a_planned_point_is_drawn_where_it_projects():
    intrinsic, extrinsic = _camera()
    rgb = np.zeros((64, 64, 3), dtype=np.uint8)
    plan = np.zeros((1, 2, 3))  # one point at the world origin, two keyframes: it projects to pixel (32, 32)
    img = np.asarray(draw_plan(rgb, plan, intrinsic, extrinsic, scale=2))
    assert img.shape == (128, 128, 3)
    assert img[64, 64].sum() > 0  # drawn at 2 x (32, 32)
    assert img[10, 110].sum() == 0  # and nowhere near the corner
    behind = np.full((1, 2, 3), [0, 0, -2.0])  # behind the camera: not drawn
    assert np.asarray(draw_plan(rgb, behind, intrinsic, extrinsic)).sum() == 0


def test_a_gif_and_its_strip_hold_the_frames(tmp_path):
    intrinsic, extrinsic = _camera()
    frames = [draw_plan(np.full((16, 16, 3), 40 * i, dtype=np.uint8), None, intrinsic, extrinsic, scale=1)
              for i in range(5)]
    gif = save_gif(frames, tmp_path / "v" / "a.gif")
    strip = gif_strip(gif, tmp_path / "strip.png", frames=3)
    from PIL import Image

    with Image.open(strip) as im:
        assert im.size == (48, 16)
        pixels = np.asarray(im.convert("RGB"))
    assert pixels[8, 8].mean() < pixels[8, 40].mean()  # first frame darker than the last
    assert not list(tmp_path.rglob("*.tmp"))
