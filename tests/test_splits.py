"""Which episodes a flow file holds out: per task, so a multi-task file keeps training episodes of every task."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from roboflow4d.data.flows import split_episodes, split_per_task
from roboflow4d.errors import RoboFlow4DError


def _episode(path, env_id: str, instruction: str):
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.attrs.update(env_id=env_id, instruction=instruction)
    return path


def test_one_task_over_several_folders_splits_as_one_pool(tmp_path):
    files = [_episode(tmp_path / folder / f"episode_{i:06d}.h5", "PickCube-v1", "pick up the cube")
             for folder in ("a", "b") for i in range(5)]
    assert np.array_equal(split_per_task(files, 0.2, seed=3), split_episodes(10, 0.2, seed=3))
    one_each = [files[0], files[5]]  # two folders of one episode: one of them is held out, as from one folder
    assert split_per_task(one_each, 0.5, seed=0).sum() == 1


def test_each_task_holds_out_its_own_share(tmp_path):
    files = [_episode(tmp_path / f"t{t}" / f"episode_{i:06d}.h5", "libero_object", f"task {t}")
             for t in range(3) for i in range(4)]
    is_val = split_per_task(files, 0.25, seed=0)
    assert is_val.reshape(3, 4).sum(1).tolist() == [1, 1, 1]
    assert np.array_equal(is_val[4:8], split_episodes(4, 0.25, seed=0))
    assert not split_per_task(files, 0.0, seed=0).any()


def test_an_unreadable_episode_is_named_with_the_fix(tmp_path):
    bad = tmp_path / "d" / "episode_000000.h5"
    bad.parent.mkdir()
    bad.write_bytes(b"not hdf5")
    with pytest.raises(RoboFlow4DError, match=r"episode_000000.h5 is not a readable roboflow4d episode .* re-run "
                                              r"`roboflow4d collect`"):
        split_per_task([bad], 0.5, seed=0)
