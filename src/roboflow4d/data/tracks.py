"""Exact 3D tracks of points on the gripper, from the simulator's link poses.

This stands in for the paper's Grounded-SAM2 + SpatialTrackerV2 pipeline: a point is attached to the gripper
link it lies on, and its world position at every frame is that link's pose times its link-frame position.
Two ways to choose the points (``TrackConfig.method``):

- ``mask`` (the paper's): pixels inside the gripper's segmentation mask in one frame (the first, or with
  ``query_frame="start"`` each sample's start frame), back-projected with depth and attached to the link
  whose segmentation id they carry;
- ``mesh``: points sampled on the gripper links' visual meshes (stored with each episode).

Fallback (the paper's "no visible gripper -> scene flow"): in simulation the gripper's pose is known even
when the camera does not see it, so with ``mask`` and fewer than ``min_mask_pixels`` gripper pixels in that
frame the points fall back to ``mesh`` points and are marked ``mesh_fallback``; their occluded points get
visibility 0, which the training loss ignores. Scene flow is therefore never needed for simulator data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from roboflow4d.config import FilterConfig, TrackConfig
from roboflow4d.data.episodes import Episode
from roboflow4d.data.filters import filter_tracks
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import backproject, invert_pose, pixel_index, project, transform_each


@dataclass
class GripperTracks:
    """N tracked points through an episode of T+1 frames."""

    points: np.ndarray  # (T+1, N, 3) world frame, metres
    uv: np.ndarray  # (T+1, N, 2) pixel coordinates in the base camera
    visibility: np.ndarray  # (T+1, N) float32 in {0, 1}
    link_index: np.ndarray  # (N,) index into Episode.links
    local: np.ndarray  # (N, 3) link-frame positions
    source: str  # "mask", "mesh" or "mesh_fallback"
    filter_counts: dict[str, int] = field(default_factory=dict)


def track_points(episode: Episode, link_index: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World positions (T+1, P, 3) of link-frame points attached to the given links."""
    return transform_each(local, episode.frames["link_poses"][:, link_index])


def visibility(episode: Episode, points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Projected pixels (T+1, P, 2) and visibility (T+1, P): inside the image, on a gripper pixel, and at
    the depth the camera measured there (within ``tolerance`` metres)."""
    uv, z = project(points, episode.frames["intrinsic"], episode.frames["extrinsic"])
    depth = episode.depth_m
    seg = episode.frames["segmentation"]
    h, w = depth.shape[1:]
    rows, cols, inside = pixel_index(uv, h, w)
    t = np.arange(len(points))[:, None]
    measured = depth[t, rows, cols]
    depth_ok = np.abs(measured - z) < tolerance
    if has_segmentation(episode):
        on_gripper = np.isin(seg[t, rows, cols], episode.gripper_seg_ids)
    else:  # recorded without a simulator: depth, where measured, is the only check
        on_gripper, depth_ok = True, depth_ok | (measured == 0)
    return uv.astype(np.float32), (inside & on_gripper & depth_ok & (z > 0)).astype(np.float32)


def has_segmentation(episode: Episode) -> bool:
    """Whether the episode's frames segment the gripper (simulated ones do; imported recordings do not)."""
    return len(episode.gripper_seg_ids) > 0


def _mesh_candidates(episode: Episode, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    num_links, per_link = episode.mesh_points.shape[:2]
    flat = rng.choice(num_links * per_link, size=min(count, num_links * per_link), replace=False)
    return flat // per_link, episode.mesh_points.reshape(-1, 3)[flat]


def gripper_pixels(segmentation: np.ndarray, depth_m: np.ndarray, link_seg_ids: np.ndarray, count: int,
                   rng: np.random.Generator, min_pixels: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Up to ``count`` random (rows, cols) of gripper-link pixels with depth; None below ``min_pixels``."""
    rows, cols = np.nonzero(np.isin(segmentation, link_seg_ids) & (depth_m > 0))
    if len(rows) < min_pixels:
        return None
    pick = rng.choice(len(rows), size=min(count, len(rows)), replace=False)
    return rows[pick], cols[pick]


def _mask_candidates(episode: Episode, count: int, rng: np.random.Generator, min_pixels: int,
                     frame: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    seg, depth = episode.frames["segmentation"][frame], episode.depth_m[frame]
    picked = gripper_pixels(seg, depth, episode.link_seg_ids, count, rng, min_pixels)
    if picked is None:
        return None
    rows, cols = picked
    world = backproject(rows, cols, depth[rows, cols], episode.frames["intrinsic"][frame],
                        episode.frames["extrinsic"][frame])
    link_of_id = {int(sid): i for i, sid in enumerate(episode.link_seg_ids)}
    link_index = np.array([link_of_id[int(sid)] for sid in seg[rows, cols]])
    local = transform_each(world, invert_pose(episode.frames["link_poses"][frame, link_index]))
    return link_index, local


def query_points(segmentation: np.ndarray, depth_m: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray,
                 link_seg_ids: np.ndarray, num_points: int, rng: np.random.Generator, *,
                 num_candidates: int = 512, min_pixels: int = 20) -> np.ndarray | None:
    """2D query points for a plan from one frame: ``num_points`` gripper pixels spread over the gripper in 3D
    (farthest-point sampling of their back-projections), as pixel centres (N, 2); None if the gripper is not
    seen (the planner then plans without points)."""
    picked = gripper_pixels(segmentation, depth_m, link_seg_ids, max(num_candidates, num_points), rng, min_pixels)
    if picked is None or len(picked[0]) < num_points:
        return None
    rows, cols = picked
    world = backproject(rows, cols, depth_m[rows, cols], intrinsic, extrinsic)
    order = farthest_point_order(world, num_points, rng)
    return np.stack([cols[order] + 0.5, rows[order] + 0.5], axis=-1).astype(np.float32)


def farthest_point_order(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``count`` points chosen by farthest-point sampling (even coverage of the gripper)."""
    chosen = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=-1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=-1))
    return np.array(chosen)


def gripper_tracks(episode: Episode, num_points: int, tracks: TrackConfig, filters: FilterConfig,
                   *, name: str = "episode", frame: int = 0) -> GripperTracks:
    """Choose candidate points in ``frame``, track them through the whole episode, filter the tracks, and keep
    ``num_points`` spread over the gripper (in 3D, at ``frame``).

    With ``mask``, a frame whose gripper pixels are fewer than ``min_mask_pixels`` or leave fewer than
    ``num_points`` tracks after filtering falls back to mesh points (``mesh_fallback``)."""
    # frame 0 keeps the seeding of files made before points could be chosen in later frames
    rng = np.random.default_rng([tracks.seed, episode.seed] + ([frame] if frame else []))
    # without segmentation (an imported recording) there are no gripper pixels to pick: mesh points
    source, tracked = tracks.method if has_segmentation(episode) else "mesh", None
    if source == "mask":
        picked = _mask_candidates(episode, tracks.num_candidates, rng, tracks.min_mask_pixels, frame)
        tracked = _tracked(episode, picked, filters, num_points) if picked is not None else None
        if tracked is None:
            source = "mesh_fallback"
    if tracked is None:
        picked = _mesh_candidates(episode, tracks.num_candidates, rng)
        tracked = _tracked(episode, picked, filters, 0)
    link_index, local, points, keep, counts = tracked
    if keep.sum() < num_points:
        raise RoboFlow4DError(
            f"{name}: --num-points {num_points} is more than the {int(keep.sum())} gripper points available "
            f"after filtering ({len(keep)} candidates, removed {counts}); lower --num-points, or raise "
            "--candidates (and, for the mesh method, mesh_points_per_link at collect time)"
        )
    survivors = np.flatnonzero(keep)
    order = survivors[farthest_point_order(points[frame, survivors], num_points, rng)]
    uv, vis = visibility(episode, points[:, order], tracks.depth_tolerance)
    return GripperTracks(points=points[:, order].astype(np.float32), uv=uv, visibility=vis,
                         link_index=link_index[order], local=local[order].astype(np.float32),
                         source=source, filter_counts=counts)


def _tracked(episode: Episode, picked: tuple[np.ndarray, np.ndarray], filters: FilterConfig, need: int):
    """Track and filter candidate points: (link_index, local, points, keep, counts), or None when fewer than
    ``need`` survive the filters."""
    link_index, local = picked
    points = track_points(episode, link_index, local)
    keep, counts = filter_tracks(points, filters)
    return None if keep.sum() < need else (link_index, local, points, keep, counts)
