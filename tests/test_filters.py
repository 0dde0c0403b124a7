import numpy as np

from roboflow4d.config import FilterConfig
from roboflow4d.data.filters import filter_tracks


def _rigid_tracks(rng, points=60, frames=40):
    """Points on a 10 cm body that translates 30 cm and rotates about z."""
    body = rng.uniform(-0.05, 0.05, size=(points, 3))
    out = []
    for t in range(frames):
        a = 0.5 * t / frames
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out.append(body @ rot.T + np.array([0.3 * t / frames, 0.0, 0.2]))
    return np.stack(out)


def test_clean_rigid_tracks_pass_untouched(rng):
    keep, counts = filter_tracks(_rigid_tracks(rng), FilterConfig())
    assert keep.all()
    assert counts == {"static": 0, "outlier": 0, "jump": 0}


def test_filter_removes_injected_static_outlier_and_jump_tracks_and_nothing_else(rng):
    tracks = _rigid_tracks(rng)
    tracks[:, 3] = tracks[0, 3]  # static: stuck where it started
    tracks[:, 7] += np.array([0.0, 0.6, 0.0])  # outlier: moves with the body but 60 cm away from it
    tracks[20:, 11] += np.array([0.0, 0.0, 0.2])  # jump: a 20 cm leap between frames 19 and 20
    keep, counts = filter_tracks(tracks, FilterConfig())
    assert counts == {"static": 1, "outlier": 1, "jump": 1}
    assert np.flatnonzero(~keep).tolist() == [3, 7, 11]


def test_thresholds_come_from_config(rng):
    tracks = _rigid_tracks(rng)
    keep, counts = filter_tracks(tracks, FilterConfig(max_step=1e-4))  # every real step is now a "jump"
    assert not keep.any() and counts["jump"] == tracks.shape[1]
