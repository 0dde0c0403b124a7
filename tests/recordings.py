"""Writing a simulator episode out as a robot would record it (a plain recording folder), for the import tests
of both simulators."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image


def write_recording(episode, folder: Path, base: np.ndarray, crop: int = 16) -> None:
    """The episode as a robot would record it: frames cropped to 4:3 (rows ``crop`` .. H - crop), depth in mm,
    calibration in the base frame, joints, gripper command and actions per frame."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    h = episode.frames["rgb"].shape[1]
    for t, (rgb, depth) in enumerate(zip(episode.frames["rgb"], episode.frames["depth"], strict=True)):
        Image.fromarray(rgb[crop: h - crop]).save(folder / "rgb" / f"{t:06d}.png")
        Image.fromarray(depth[crop: h - crop].astype(np.uint16)).save(folder / "depth" / f"{t:06d}.png")
    intrinsic = episode.frames["intrinsic"][0].astype(np.float64).copy()
    intrinsic[1, 2] -= crop
    extrinsic = np.vstack([episode.frames["extrinsic"][0], [0, 0, 0, 1]]) @ base  # base -> camera
    (folder / "calibration.json").write_text(json.dumps({"intrinsic": intrinsic.tolist(),
                                                         "extrinsic": extrinsic[:3].tolist()}))
    (folder / "instruction.txt").write_text(episode.instruction)
    actions = np.vstack([episode.actions, episode.actions[-1:]])  # one per state
    np.save(folder / "joints.npy", episode.frames["qpos"])
    np.save(folder / "gripper.npy", actions[:, -1])
    np.save(folder / "actions.npy", actions)
