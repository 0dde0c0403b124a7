import numpy as np
import pytest

from roboflow4d.config import FlowConfig, SegmentConfig
from roboflow4d.data.segments import atomic_segments, gripper_signal, keyframe_times, start_frames
from roboflow4d.errors import RoboFlow4DError


def test_gripper_signal_repeats_last_command_and_binarises():
    assert gripper_signal(np.array([1.0, 1.0, -1.0])).tolist() == [1, 1, 0, 0]


def test_no_change_gives_one_segment():
    assert atomic_segments(np.ones(50, dtype=int), SegmentConfig()) == [(0, 49)]


def test_clean_grasp_and_release_gives_three_segments():
    state = np.array([1] * 30 + [0] * 40 + [1] * 20)
    assert atomic_segments(state, SegmentConfig(debounce=3, min_length=10)) == [(0, 30), (30, 70), (70, 89)]


def test_debounce_ignores_an_oscillating_gripper_signal():
    # open for 20 frames, then flickers of 1-2 frames, then a stable close
    state = np.array([1] * 20 + [0, 1, 0, 0, 1, 0, 1, 1, 0] + [0] * 30)
    segments = atomic_segments(state, SegmentConfig(debounce=3, min_length=5))
    # the first flicker at 20 holds only one frame; the close that holds >= 3 frames starts at frame 28
    assert segments == [(0, 28), (28, len(state) - 1)]
    # with a 1-frame debounce every flicker is a change, and the short pieces are dropped by l_min
    short = atomic_segments(state, SegmentConfig(debounce=1, min_length=5))
    assert short == [(0, 20), (28, len(state) - 1)]


def test_short_segments_are_dropped():
    state = np.array([1] * 30 + [0] * 5 + [1] * 30)
    assert atomic_segments(state, SegmentConfig(debounce=3, min_length=10)) == [(0, 30), (35, 64)]


def test_change_in_the_last_frames_does_not_count():
    state = np.array([1] * 40 + [0, 0])
    assert atomic_segments(state, SegmentConfig(debounce=3)) == [(0, 41)]


@pytest.mark.parametrize("warp", ["goal", "paper"])
@pytest.mark.parametrize("start,end,k,gamma", [(0, 60, 10, 1.5), (5, 9, 10, 2.0), (3, 4, 5, 1.0), (0, 100, 20, 3)])
def test_keyframes_are_monotone_and_span_start_to_goal(start, end, k, gamma, warp):
    t = keyframe_times(start, end, k, gamma, warp)
    assert t.shape == (k,)
    assert t[0] == start and t[-1] == end
    assert np.all(np.diff(t) >= 0)


def test_paper_warp_is_the_printed_formula():
    k, gamma, start, end = 8, 2.0, 3, 50
    u = (np.arange(k) / (k - 1)) ** gamma
    np.testing.assert_array_equal(keyframe_times(start, end, k, gamma, "paper"),
                                  np.floor(start + u * (end - start) + 1e-9).astype(int))


def test_goal_warp_puts_keyframes_near_the_goal_and_paper_warp_near_the_start():
    goal = keyframe_times(0, 100, 11, 2.0, "goal")
    paper = keyframe_times(0, 100, 11, 2.0, "paper")
    assert (goal > 50).sum() > (goal < 50).sum()
    assert (paper < 50).sum() > (paper > 50).sum()
    np.testing.assert_array_equal(keyframe_times(0, 100, 11, 1.0, "goal"), keyframe_times(0, 100, 11, 1.0, "paper"))


def test_start_frames_stop_before_the_goal():
    assert start_frames((10, 20), 3).tolist() == [10, 13, 16, 19]


def test_history_frames_end_at_the_start_frame_and_with_first_frame_begin_at_the_episodes_first():
    from roboflow4d.data.flows import history_frames
    from roboflow4d.model.planning import model_history

    assert history_frames(5, 3).tolist() == [3, 4, 5]
    assert history_frames(1, 3).tolist() == [0, 0, 1]
    assert history_frames(5, 3, first_frame=True).tolist() == [0, 4, 5]
    assert history_frames(1, 3, first_frame=True).tolist() == [0, 0, 1]
    assert history_frames(0, 2, first_frame=True).tolist() == [0, 0]
    # at run time the planner reads the same frames from the episode's frames so far
    for t in range(7):
        for n in (2, 3):
            for first in (False, True):
                assert model_history(list(range(t + 1)), n, first) == history_frames(t, n, first).tolist()
    with pytest.raises(RoboFlow4DError, match="--first-frame needs --history >= 2"):
        FlowConfig(history=1, first_frame=True)
