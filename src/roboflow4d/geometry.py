"""Pinhole camera geometry (OpenCV convention) and rigid transforms, in NumPy.

Pixel (row i, column j) covers [j, j+1) x [i, i+1) in image coordinates (u, v), so its centre is
(j + 0.5, i + 0.5); this matches the intrinsics ManiSkill3 reports (principal point at W/2, H/2).
"""

from __future__ import annotations

import numpy as np


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Apply a (..., 4, 4) or (..., 3, 4) pose to (..., P, 3) points."""
    return points @ np.swapaxes(pose[..., :3, :3], -1, -2) + pose[..., None, :3, 3]


def transform_each(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Apply one pose per point: (..., P, 4, 4) poses to (P, 3) points -> (..., P, 3)."""
    return np.einsum("...pij,pj->...pi", poses[..., :3, :3], points) + poses[..., :3, 3]


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    inv = np.zeros_like(pose)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rot_t
    inv[..., :3, 3] = -(rot_t @ pose[..., :3, 3:4])[..., 0]
    inv[..., 3, 3] = 1.0
    return inv


def project(points: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., P, 3) -> pixel coordinates (..., P, 2) and camera depth z (..., P)."""
    cam = transform(points, extrinsic)
    z = cam[..., 2]
    uvw = cam @ np.swapaxes(intrinsic, -1, -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    return uv, z


def backproject(rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, intrinsic: np.ndarray,
                extrinsic: np.ndarray) -> np.ndarray:
    """Pixel centres with their depth (metres, along the optical axis) -> world points (P, 3)."""
    uv1 = np.stack([cols + 0.5, rows + 0.5, np.ones_like(depth)], axis=-1)
    cam = (uv1 @ np.linalg.inv(intrinsic).T) * depth[:, None]
    world_from_cam = invert_pose(np.vstack([extrinsic, [0, 0, 0, 1]]))
    return transform(cam, world_from_cam)


def pixel_index(uv: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row and column indices of the pixels containing ``uv``, and whether they lie inside the image."""
    finite = np.isfinite(uv).all(-1)
    uv = np.where(finite[..., None], uv, -1.0)
    cols = np.floor(uv[..., 0]).astype(np.int64)
    rows = np.floor(uv[..., 1]).astype(np.int64)
    inside = finite & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    return np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1), inside


def surface_samples(mesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` points (count, 3) drawn uniformly by area on a triangle mesh (anything with ``area_faces``
    and ``triangles``, e.g. a trimesh.Trimesh), from the given generator so that they are reproducible."""
    areas = mesh.area_faces / mesh.area_faces.sum()
    faces = rng.choice(len(areas), size=count, p=areas)
    uv = rng.random((count, 2))
    flip = uv.sum(1) > 1
    uv[flip] = 1 - uv[flip]
    tri = mesh.triangles[faces]
    return (tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])).astype(np.float32)
