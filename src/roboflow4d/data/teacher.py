"""3D teacher features for the alignment loss.

The paper aligns the 3D perceiver with a frozen VGGT's mean-pooled embedding. VGGT weights cannot be had
offline, so the default teacher is geometric and exact: the observation's depth is back-projected into a
world-frame point map, which is pooled on a ``grid x grid`` layout of image cells; each cell contributes the
mean world position of its valid pixels (metres) and the fraction of pixels with depth, i.e.
``4 * grid**2`` numbers per frame. It tells the model where the visible surfaces are in 3D, which is what
the alignment is meant to teach.

Features computed elsewhere (e.g. VGGT) can be imported from an HDF5 file with one dataset per episode,
named like the episode file without ``.h5`` (``episode_000007``), of shape (T+1, D).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from roboflow4d.data.episodes import Episode
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import backproject


def geometric_teacher(episode: Episode, grid: int) -> np.ndarray:
    """(T+1, 4 * grid**2) pooled world point-map features."""
    depth = episode.depth_m
    frames, h, w = depth.shape
    if h % grid or w % grid:
        raise RoboFlow4DError(f"teacher grid {grid} must divide the image size {h}x{w}")
    rows, cols = np.mgrid[0:h, 0:w]
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    out = np.zeros((frames, grid, grid, 4), dtype=np.float32)
    for t in range(frames):
        d = depth[t].reshape(-1)
        world = backproject(rows, cols, d, episode.frames["intrinsic"][t], episode.frames["extrinsic"][t])
        valid = (d > 0).astype(np.float32)
        cells = np.concatenate([world * valid[:, None], valid[:, None]], axis=1)
        cells = cells.reshape(grid, h // grid, grid, w // grid, 4).sum(axis=(1, 3))
        count = np.maximum(cells[..., 3:], 1.0)
        out[t, ..., :3] = cells[..., :3] / count
        out[t, ..., 3] = cells[..., 3] / (h * w / grid**2)
    return out.reshape(frames, -1)


def imported_teacher(path: str | Path, name: str, num_frames: int) -> np.ndarray:
    """Features for one episode from an external file (see module docstring)."""
    try:
        with h5py.File(path, "r") as f:
            if name not in f:
                raise RoboFlow4DError(f"teacher file {path} has no dataset {name!r}; it needs one per episode")
            feats = f[name][()].astype(np.float32)
    except OSError as err:
        raise RoboFlow4DError(f"cannot read teacher file {path}: {err}") from err
    if feats.ndim != 2 or feats.shape[0] != num_frames:
        raise RoboFlow4DError(f"teacher {path}:{name} has shape {feats.shape}; expected ({num_frames}, D)")
    return feats
