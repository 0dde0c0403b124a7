"""A PyTorch Dataset over a flow file (schema in :mod:`roboflow4d.data.flow_file`)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from roboflow4d.data.flow_file import SPLITS, open_flow_file
from roboflow4d.errors import RoboFlow4DError


def collate_samples(items: list[dict]) -> dict:
    """Stack FlowDataset items into a batch; strings (the instructions) stay a list."""
    out = {}
    for key in items[0]:
        values = [item[key] for item in items]
        out[key] = values if isinstance(values[0], str) else torch.stack(values)
    return out


_INDEX_FIELDS = ("episode", "start_t", "history_t", "instruction", "keyframe_t")


class FlowDataset(Dataset):
    """Flow samples of one split.

    Each item is a dict:

    - ``images``: (n, 3, H, W) float32 in [0, 1], the history frames oldest first (last = start frame);
    - ``instruction``: str;
    - ``query_uv``: (N, 2) float32 pixel coordinates of the points at the start frame;
    - ``flow``: (N, K, 3) float32, metres, world frame; ``visibility``: (N, K) float32 in [0, 1];
    - ``teacher``: (D,) float32 teacher feature of the start frame;
    - ``keyframe_t``: (K,) int64; ``episode``, ``start_t``: int64 scalars.
    """

    def __init__(self, path: str | Path, split: str = "train"):
        if split not in (*SPLITS, "all"):
            raise RoboFlow4DError(f"split must be 'train', 'val', 'test' or 'all', got {split!r}")
        self.path = Path(path)
        with open_flow_file(self.path) as f:
            sel = np.ones(f["split"].shape[0], dtype=bool) if split == "all" else f["split"][()] == SPLITS[split]
            self.indices = np.flatnonzero(sel)
            if len(self.indices) == 0:
                raise RoboFlow4DError(f"{self.path} has no {split!r} samples; re-run make-flows with more "
                                      "episodes or another --val-fraction")
            self.num_points, self.num_keyframes = f["flow"].shape[1:3]
            self.history = f["history_t"].shape[1]
            # the oldest history frame is the episode's first (make-flows --first-frame)
            self.first_frame = bool(json.loads(f.attrs.get("config", "{}")).get("first_frame", False))
            self.teacher_dim = f["episodes/0/teacher"].shape[1]
            self.episode_names = [n.decode() if isinstance(n, bytes) else n for n in f["episode_names"][()]]
            self.stats = {k: torch.from_numpy(f[f"stats/{k}"][()]) for k in f["stats"]}
            # each sample's small index fields, held in memory: one HDF5 read costs about a millisecond
            self._index = {name: f[name][()][self.indices] for name in _INDEX_FIELDS}
        self._file: h5py.File | None = None  # opened lazily, once per worker process
        self._episodes: dict[int, dict[str, h5py.Dataset]] = {}

    def __len__(self) -> int:
        return len(self.indices)

    def instructions(self) -> list[str]:
        """The distinct instructions of the split: the tasks a model trained on it knows."""
        return sorted({i.decode() if isinstance(i, bytes) else str(i) for i in self._index["instruction"]})

    def _h5(self) -> h5py.File:
        if self._file is None:
            self._file = h5py.File(self.path, "r")
        return self._file

    def _episode(self, episode: int) -> dict[str, h5py.Dataset]:
        """The episode's ``rgb`` and ``teacher`` datasets, looked up once per open file."""
        if episode not in self._episodes:
            group = self._h5()[f"episodes/{episode}"]
            self._episodes[episode] = {"rgb": group["rgb"], "teacher": group["teacher"]}
        return self._episodes[episode]

    def __getitem__(self, item: int) -> dict:
        try:
            return self._sample(item)
        except OSError as err:  # HDF5 could not read or decompress what the file holds there
            raise RoboFlow4DError(f"{self.path} is damaged: its sample {item} cannot be read ({err}); remake it "
                                  f"with `roboflow4d make-flows --out {self.path}`") from err

    def _sample(self, item: int) -> dict:
        f = self._h5()
        i = int(self.indices[item])
        episode, start, instruction = (self._index[name][item] for name in ("episode", "start_t", "instruction"))
        group = self._episode(int(episode))
        # one read per frame: h5py's list indexing reads every chunk between the first and last frame asked
        # for (50 ms for frames 0 and 50 of an episode, against 0.1 ms for the two alone)
        images = np.stack([group["rgb"][int(t)] for t in self._index["history_t"][item]])
        return {
            "images": torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0),
            "instruction": instruction.decode() if isinstance(instruction, bytes) else str(instruction),
            "query_uv": torch.from_numpy(f["query_uv"][i]),
            "flow": torch.from_numpy(f["flow"][i]),
            "visibility": torch.from_numpy(f["visibility"][i]),
            "teacher": torch.from_numpy(group["teacher"][int(start)]),
            "keyframe_t": torch.from_numpy(self._index["keyframe_t"][item].astype(np.int64)),
            "episode": torch.tensor(int(episode)),
            "start_t": torch.tensor(int(start)),
        }

    def __getstate__(self):  # h5py handles do not cross process boundaries
        state = self.__dict__.copy()
        state["_file"], state["_episodes"] = None, {}
        return state
