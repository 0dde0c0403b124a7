"""The flow file: its schema, its version, and opening one (written by :mod:`roboflow4d.data.flows`, read by
:class:`~roboflow4d.data.dataset.FlowDataset`).

Flow-file schema (``schema_version`` 1). S samples, N points, K keyframes, n history frames, E episodes:

=========================  ==================  ==============================================================
dataset                    shape, dtype        meaning
=========================  ==================  ==============================================================
``flow``                   (S, N, K, 3) f32    point positions at the keyframes, world frame, metres
``visibility``             (S, N, K) f32       1 where the camera sees the point at that keyframe, else 0
``query_uv``               (S, N, 2) f32       the points' pixel coordinates at the start frame
``keyframe_t``             (S, K) int32        frame index of each keyframe (t_0 = start, t_{K-1} = goal)
``history_t``              (S, n) int32        image history frames, oldest first, ending at the start frame
                                               (with ``first_frame`` the oldest is frame 0)
``episode``                (S,) int32          index into ``episode_names``
``segment``                (S,) int32          atomic segment index within the episode
``start_t``                (S,) int32          start frame
``split``                  (S,) uint8          0 train, 1 validation, 2 test (split by episode)
``instruction``            (S,) str            the task instruction
``episode_names``          (E,) str            e.g. ``PushCube-v1/episode_000003``
``episodes/<i>/rgb``       (T+1, H, W, 3) u8   the episode's images, stored once (samples refer to them)
``episodes/<i>/intrinsic`` (T+1, 3, 3) f32     camera intrinsics (OpenCV)
``episodes/<i>/extrinsic`` (T+1, 3, 4) f32     world -> camera
``episodes/<i>/teacher``   (T+1, D) f32        3D teacher feature per frame (see roboflow4d.data.teacher)
``stats/*``                                    normalisation statistics over the training samples:
                                               ``position_mean``/``position_std`` (3,),
                                               ``displacement_mean``/``displacement_std`` (K, 3) of
                                               flow[:, :, k] - flow[:, :, 0]
=========================  ==================  ==============================================================

Episode groups carry attributes ``name``, ``seed``, ``instruction``, ``split``, ``track_source`` (how
the points were chosen: ``mask``, ``mesh`` or ``mesh_fallback``; with ``query_frame="start"`` every way used
by its samples, comma-separated), ``filter_counts`` (JSON, of the first frame's choice) and ``segments``
(JSON list of [s, e]). The file carries ``schema_version``,
``config`` (the FlowConfig as JSON), ``teacher`` (which teacher made the features) and ``split_from`` (the
flow file whose held-out episodes were kept, ``--val-from``; empty for a seeded random split).
"""

from __future__ import annotations

from pathlib import Path

import h5py

from roboflow4d.errors import RoboFlow4DError

FLOW_SCHEMA_VERSION = 1
_SAMPLE_KEYS = ("flow", "visibility", "query_uv", "keyframe_t", "history_t", "episode", "start_t", "split",
                "instruction")
SPLITS = {"train": 0, "val": 1, "test": 2}  # test: a sealed test file's episodes (make-flows --test)


def open_versioned(path: str | Path, what: str, schema_version: int, fix: str) -> h5py.File:
    """Open an HDF5 file of ours (``what``: "flow", say) and check its schema version; errors name the file
    and end with ``fix``, how to remake it."""
    path = Path(path)
    if not path.is_file():
        raise RoboFlow4DError(f"{what} file {path} does not exist; {fix}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise RoboFlow4DError(f"{path} is not a readable HDF5 {what} file ({err}); {fix}") from err
    version = int(f.attrs.get("schema_version", -1))
    if version != schema_version:
        f.close()
        raise RoboFlow4DError(f"{path}: {what} schema_version {version}, expected {schema_version}; {fix}")
    return f


def open_flow_file(path: str | Path) -> h5py.File:
    """Open and check a flow file; errors name the file and how to remake it."""
    path = Path(path)
    fix = f"remake it with `roboflow4d make-flows --out {path}`"
    f = open_versioned(path, "flow", FLOW_SCHEMA_VERSION, fix)
    missing = [k for k in (*_SAMPLE_KEYS, "episode_names", "stats/position_mean") if k not in f]
    if missing:
        f.close()
        raise RoboFlow4DError(f"{path} lacks {', '.join(missing)}; {fix}")
    s, n, k, three = f["flow"].shape
    expected = {"visibility": (s, n, k), "query_uv": (s, n, 2), "keyframe_t": (s, k), "episode": (s,),
                "start_t": (s,), "split": (s,), "instruction": (s,)}
    wrong = [f"{key} {f[key].shape} != {shape}" for key, shape in expected.items() if f[key].shape != shape]
    if three != 3 or f["history_t"].shape[0] != s:
        wrong.append(f"flow {f['flow'].shape} / history_t {f['history_t'].shape}")
    if wrong:
        f.close()
        raise RoboFlow4DError(f"{path}: inconsistent shapes: {'; '.join(wrong)}; {fix}")
    return f
