import numpy as np

from roboflow4d.geometry import backproject, invert_pose, pixel_index, project, transform


def _pose(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q, rng.normal(size=3)
    return pose


def test_invert_pose(rng):
    pose = _pose(rng)
    np.testing.assert_allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-12)


def test_project_then_backproject_returns_the_points(rng):
    intrinsic = np.array([[64.0, 0, 64], [0, 64.0, 64], [0, 0, 1]])
    extrinsic = _pose(rng)[:3]
    cam = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1, 2, 50)])
    world = transform(cam, invert_pose(np.vstack([extrinsic, [0, 0, 0, 1]])))
    uv, z = project(world, intrinsic, extrinsic)
    np.testing.assert_allclose(z, cam[:, 2], atol=1e-9)
    # back-projection takes pixel centres: feed it the sub-pixel position as row/col minus 0.5
    back = backproject(uv[:, 1] - 0.5, uv[:, 0] - 0.5, z, intrinsic, extrinsic)
    np.testing.assert_allclose(back, world, atol=1e-9)


def test_pixel_index_flags_points_outside_and_non_finite():
    uv = np.array([[0.2, 0.7], [127.9, 3.0], [128.0, 3.0], [-0.1, 5.0], [np.nan, 1.0]])
    rows, cols, inside = pixel_index(uv, 128, 128)
    assert inside.tolist() == [True, True, False, False, False]
    assert rows[:2].tolist() == [0, 3] and cols[:2].tolist() == [0, 127]
