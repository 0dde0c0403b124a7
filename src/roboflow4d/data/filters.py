"""The paper's three-stage track filter: near-static tracks, outlier points, implausible jumps."""

from __future__ import annotations

import numpy as np

from roboflow4d.config import FilterConfig


def filter_tracks(tracks: np.ndarray, config: FilterConfig) -> tuple[np.ndarray, dict[str, int]]:
    """Which of the (T, P, 3) tracks to keep, and how many each stage removed.

    Stages run in order, each on what the previous left:
    1. static: the track never moves farther than ``static_max_motion`` from where it starts;
    2. outlier: at the first frame the point lies more than ``max(outlier_mad_k * MAD, outlier_min_distance)``
       from the median point (catches back-projected background pixels at mask edges);
    3. jump: some inter-frame step exceeds ``max_step``.
    """
    keep = np.ones(tracks.shape[1], dtype=bool)
    counts = {}

    motion = np.linalg.norm(tracks - tracks[:1], axis=-1).max(axis=0)
    static = motion <= config.static_max_motion
    counts["static"] = int((keep & static).sum())
    keep &= ~static

    if keep.any():
        start = tracks[0]
        dist = np.linalg.norm(start - np.median(start[keep], axis=0), axis=-1)
        mad = np.median(np.abs(dist[keep] - np.median(dist[keep])))
        outlier = dist > max(config.outlier_mad_k * mad, config.outlier_min_distance)
        counts["outlier"] = int((keep & outlier).sum())
        keep &= ~outlier
    else:
        counts["outlier"] = 0

    steps = np.linalg.norm(np.diff(tracks, axis=0), axis=-1).max(axis=0) if len(tracks) > 1 else np.zeros(len(keep))
    jump = steps > config.max_step
    counts["jump"] = int((keep & jump).sum())
    keep &= ~jump
    return keep, counts
