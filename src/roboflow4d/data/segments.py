"""Atomic tasks from the gripper signal, and goal-oriented keyframes inside them (paper §3.5).

Frames are observation frames 0..T; the gripper signal g has one value per frame (the command of the action
taken at that frame; the last frame repeats the last command). b_t = 1[g_t > 0] (1 = open).

A change of b at frame c counts only if the new state holds for ``debounce`` frames (c .. c+debounce-1);
shorter flickers are ignored. Accepted changes c_1 < c_2 < ... split 0..T into segments [s, e] with
e_i = s_{i+1} = c_i: the frame where the command changes is the goal of the segment it ends (the pose at
which the gripper closes or opens) and the first frame of the next. Segments with fewer than ``min_length``
frames are dropped. With no accepted change there is one segment [0, T].
"""

from __future__ import annotations

import numpy as np

from roboflow4d.config import SegmentConfig


def gripper_signal(gripper_command: np.ndarray) -> np.ndarray:
    """Per-frame binary gripper state (T+1,) from the per-step commands (T,)."""
    command = np.asarray(gripper_command, dtype=np.float32)
    return (np.append(command, command[-1]) > 0).astype(np.int8)


def atomic_segments(state: np.ndarray, config: SegmentConfig) -> list[tuple[int, int]]:
    """Inclusive frame ranges [s, e] of the atomic tasks in a binary per-frame gripper state."""
    state = np.asarray(state)
    last = len(state) - 1
    changes = []
    current = state[0]
    for c in range(1, len(state)):
        if state[c] != current and np.all(state[c : c + config.debounce] == state[c]) \
                and c + config.debounce <= len(state):
            changes.append(c)
            current = state[c]
    bounds = [0, *changes, last]
    segments = [(s, e) for s, e in zip(bounds[:-1], bounds[1:], strict=True) if e - s + 1 >= config.min_length]
    return segments if changes else [(0, last)]


def keyframe_warp(num_keyframes: int, gamma: float, warp: str = "goal") -> np.ndarray:
    """Warped keyframe positions u_k in [0, 1], k = 0..K-1.

    The paper writes u_k = (k/(K-1))^gamma and says that gamma > 1 puts more keyframes near the goal; but that
    formula, being convex, puts them near the *start*. ``warp="goal"`` (the default) does what the paper says
    it intends: u_k = 1 - (1 - k/(K-1))^gamma, dense near the goal for gamma > 1. ``warp="paper"`` is the
    printed formula, for comparison. Both are the identity for gamma = 1.
    """
    x = np.arange(num_keyframes) / (num_keyframes - 1)
    if warp == "goal":
        return 1.0 - (1.0 - x) ** gamma
    if warp == "paper":
        return x**gamma
    raise ValueError(f"unknown keyframe warp {warp!r}")


def keyframe_times(start: int, end: int, num_keyframes: int, gamma: float, warp: str = "goal") -> np.ndarray:
    """t_k = floor(start + u_k (end - start)) with u_k from :func:`keyframe_warp`.

    Monotone non-decreasing, t_0 = start, t_{K-1} = end. When fewer than K frames remain, frames repeat
    (the flow then holds still at the repeated keyframes); start frames are never placed at the goal itself.
    """
    u = keyframe_warp(num_keyframes, gamma, warp)
    times = np.floor(start + u * (end - start) + 1e-9).astype(np.int64)
    times[-1] = end
    return times


def start_frames(segment: tuple[int, int], stride: int) -> np.ndarray:
    """Start frames s, s+stride, ... strictly before the segment's goal frame."""
    s, e = segment
    return np.arange(s, e, stride)
