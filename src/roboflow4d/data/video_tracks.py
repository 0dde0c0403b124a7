"""Gripper tracks from the video itself, for recordings without joint states (import path (c)).

Points are chosen among the pixels of a user-given mask of the gripper in the first frame (with depth there),
followed from frame to frame by OpenCV's pyramidal Lucas-Kanade tracker, and lifted to 3D with the depth at
each tracked pixel. A point is lost (visibility 0 from then on, its position held) when the tracker fails,
when tracking it back to the previous frame misses by more than ``max_backtrack_px``, or when it leaves the
image or its depth; then the three-stage filter of the flow data removes static, outlying and jumping
tracks. The tracker is much rougher than the paper's (SpatialTrackerV2 on a GPU) and than forward kinematics:
``docs/results/import.md`` measures how much.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import backproject, pixel_index


@dataclass(frozen=True)
class VideoTrackConfig:
    num_candidates: int = 256
    window: int = 15  # pixels: the search window (9, 15 and 21 tried on demos 0-9 of PickCube; docs/results/import.md)
    levels: int = 3  # pyramid levels
    max_backtrack_px: float = 1.0


def lk_tracks(rgb: np.ndarray, depth_m: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray,
              mask: np.ndarray, rng: np.random.Generator,
              config: VideoTrackConfig = VideoTrackConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (F, P, 3) world, uv (F, P, 2), visibility (F, P)) of points started in ``mask`` at frame 0.
    ``intrinsic`` (F, 3, 3) and ``extrinsic`` (F, 3, 4) world -> camera per frame."""
    import cv2

    rows, cols = np.nonzero(mask & (depth_m[0] > 0))
    if len(rows) < 8:
        raise RoboFlow4DError(f"the gripper mask holds {len(rows)} pixels with depth in the first frame; tracking "
                              "from the video needs the gripper visible there (and depth)")
    pick = rng.choice(len(rows), size=min(config.num_candidates, len(rows)), replace=False)
    uv = np.stack([cols[pick] + 0.5, rows[pick] + 0.5], -1).astype(np.float32)
    f, p = len(rgb), len(uv)
    h, w = depth_m.shape[1:]
    all_uv = np.zeros((f, p, 2), np.float32)
    alive = np.zeros((f, p), bool)
    all_uv[0], alive[0] = uv, True
    grey = [cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2GRAY) for x in rgb]
    params = {"winSize": (config.window, config.window), "maxLevel": config.levels,
              "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    for t in range(1, f):
        prev = (all_uv[t - 1] - 0.5).reshape(-1, 1, 2)  # OpenCV's pixel centres are integers
        nxt, ok, _ = cv2.calcOpticalFlowPyrLK(grey[t - 1], grey[t], prev, None, **params)
        back, ok_back, _ = cv2.calcOpticalFlowPyrLK(grey[t], grey[t - 1], nxt, None, **params)
        miss = np.linalg.norm(back - prev, axis=-1).reshape(-1)
        moved = nxt.reshape(-1, 2) + 0.5
        good = alive[t - 1] & ok.reshape(-1).astype(bool) & ok_back.reshape(-1).astype(bool) & \
            (miss < config.max_backtrack_px)
        all_uv[t] = np.where(good[:, None], moved, all_uv[t - 1])
        alive[t] = good
    r, c, inside = pixel_index(all_uv, h, w)
    times = np.broadcast_to(np.arange(f)[:, None], (f, p))
    depth = depth_m[times, r, c]
    alive = np.logical_and.accumulate(alive & inside & (depth > 0), axis=0)  # once lost, never found again
    points = np.zeros((f, p, 3), np.float32)
    for t in range(f):
        points[t] = backproject(r[t], c[t], np.where(depth[t] > 0, depth[t], 1.0), intrinsic[t], extrinsic[t])
    # a lost point stays where it was last seen, so a plan does not learn its jump to nowhere
    for t in range(1, f):
        points[t] = np.where(alive[t][:, None], points[t], points[t - 1])
    return points, all_uv, alive.astype(np.float32)
