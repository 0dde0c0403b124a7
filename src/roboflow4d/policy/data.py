"""Policy training samples from demo folders (one per task for a multi-task policy), with flow plans from a
flow file (oracle) or a world model.

A sample is one control step t of a demonstration: the last ``obs_horizon`` frames and states (the first
frame repeated before the start), the next ``pred_horizon`` actions (the last action repeated past the end),
and, for a flow policy, a plan. In the closed loop a plan is made when an atomic task starts and then held
while the policy acts, so a policy must cope with plans made some steps ago. Each sample therefore takes the
plan of a start frame s in [t - max_plan_age, t] of the same atomic segment, drawn once with the dataset's
seed (fixed per sample, so that training is reproducible and resumable). Steps with no such start frame
(before the first segment begins or in a segment too short to keep) have no plan.

Plan sources: ``oracle`` (the ground-truth flow of the flow file: an upper bound) and ``model`` (plans of a
frozen RoboFlow4D for the same flow samples, see :mod:`roboflow4d.policy.plans`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset
from tqdm import tqdm

from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.flow_file import SPLITS, open_flow_file
from roboflow4d.data.flows import split_episodes
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.policy.config import PolicyConfig


def episode_state(episode) -> np.ndarray:
    """The policy's proprioceptive state (T+1, 16): joint positions (9) and TCP pose (7)."""
    return np.concatenate([episode.frames["qpos"], episode.frames["tcp_pose"]], axis=1).astype(np.float32)


def resize_frames(rgb: np.ndarray, size: int) -> torch.Tensor:
    """(T, H, W, 3) uint8 -> (T, 3, size, size) uint8, antialiased."""
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float()
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8)


class PolicyDataset(Dataset):
    def __init__(self, demos: str | Path | Sequence[str | Path], split: str, config: PolicyConfig, *,
                 flows: str | Path | None = None, plans: np.ndarray | None = None, max_plan_age: int = 8,
                 val_fraction: float = 0.1, seed: int = 0, progress: bool = False):
        if split not in (*SPLITS, "all"):
            raise RoboFlow4DError(f"split must be 'train', 'val' or 'all', got {split!r}")
        if config.use_flow and flows is None:
            raise RoboFlow4DError("a flow policy needs a flow file (--flows FILE.h5 from `roboflow4d make-flows`)")
        self.config = config
        folders = [demos] if isinstance(demos, str | Path) else list(demos)
        files = [f for folder in folders for f in episode_files(folder)]
        is_val = split_episodes(len(files), val_fraction, seed)
        flow_index = self._flow_episodes(flows, files) if flows is not None else None
        if flow_index is not None:  # the flow file's split decides, so a world model never saw val episodes
            is_val = np.array([flow_index[f][1] for f in files])
        self.images, self.states, self.actions, self.instructions = [], [], [], []
        self.wrist_images = []
        self.samples: list[tuple[int, int]] = []
        local_of_flow: dict[int, int] = {}  # flow-file episode index -> index into self.images
        for path, val in zip(tqdm(files, desc=f"load {split}", disable=not progress), is_val, strict=True):
            if split != "all" and bool(val) != (split == "val"):
                continue
            episode = read_episode(path)
            if episode.actions.shape[1] != config.action_dim:
                raise RoboFlow4DError(f"{path}: actions have {episode.actions.shape[1]} dimensions, the policy "
                                      f"config says {config.action_dim}; set action_dim to match")
            e = len(self.images)
            self.images.append(resize_frames(episode.frames["rgb"], config.image_size))
            if config.wrist_camera:
                if "wrist_rgb" not in episode.frames:
                    raise RoboFlow4DError(f"{path} has no wrist camera images: collect the demos with --wrist "
                                          "for a wrist_camera policy")
                self.wrist_images.append(resize_frames(episode.frames["wrist_rgb"], config.image_size))
            self.states.append(torch.from_numpy(episode_state(episode)))
            self.actions.append(torch.from_numpy(episode.actions.astype(np.float32)))
            self.instructions.append(episode.instruction)
            self.samples += [(e, t) for t in range(episode.num_steps)]
            if flow_index is not None:
                local_of_flow[flow_index[path][0]] = e
        if not self.samples:
            raise RoboFlow4DError(f"{', '.join(map(str, folders))} has no {split!r} episodes")
        self.plans = None
        if config.use_flow:
            self._attach_plans(flows, plans, local_of_flow, max_plan_age, seed)

    @staticmethod
    def _flow_episodes(flows: str | Path, files: list[Path]) -> dict:
        """Each demo file's flow-file episode and whether it is held out, keyed by the file's stem. A flow
        file names its episodes ``folder/stem`` (make-flows); the stem alone matches where it is unique (a
        demo folder reached under another name)."""
        with open_flow_file(flows) as f:
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["episode_names"][()]]
            splits = [f[f"episodes/{i}"].attrs["split"] == "val" for i in range(len(names))]
        by_name = {name: (i, split) for i, (name, split) in enumerate(zip(names, splits, strict=True))}
        stems = [Path(name).name for name in names]
        by_stem = {s: by_name[n] for s, n in zip(stems, names, strict=True)} if len(set(stems)) == len(stems) else {}
        index, missing = {}, []
        for path in files:
            found = by_name.get(f"{path.parent.name}/{path.stem}") or by_stem.get(path.stem)
            if found is None:
                missing.append(f"{path.parent.name}/{path.stem}")
            index[path] = found
        if missing:
            raise RoboFlow4DError(f"{flows} has no flows for {len(missing)} of these demos (e.g. "
                                  f"{missing[0]}); make the flow file from the same demo folders")
        return index

    def _attach_plans(self, flows, plans, local_of_flow: dict[int, int], max_plan_age: int, seed: int) -> None:
        with open_flow_file(flows) as f:
            episode, start = f["episode"][()], f["start_t"][()]
            end = f["keyframe_t"][:, -1]
            self.plans = torch.from_numpy(np.asarray(f["flow"][()] if plans is None else plans, dtype=np.float32))
            self.flow_mean, self.flow_std = f["stats/position_mean"][()], f["stats/position_std"][()]
        if self.plans.shape[0] != len(episode):
            raise RoboFlow4DError(f"{len(self.plans)} cached plans for {len(episode)} flow samples in {flows}: "
                                  "remake the plan cache")
        by_episode: dict[int, list[int]] = {}  # local episode -> its flow samples
        for i, fe in enumerate(episode):
            if int(fe) in local_of_flow:
                by_episode.setdefault(local_of_flow[int(fe)], []).append(i)
        rng = np.random.default_rng(seed)
        self.plan_index = np.full(len(self.samples), -1, dtype=np.int64)
        for j, (e, t) in enumerate(self.samples):
            cand = [i for i in by_episode.get(e, []) if t - max_plan_age <= start[i] <= t <= end[i]]
            if cand:
                self.plan_index[j] = cand[rng.integers(len(cand))]

    def action_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        a = torch.cat(self.actions)
        return a.min(0).values, a.max(0).values

    def state_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        s = torch.cat(self.states)
        return s.min(0).values, s.max(0).values

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, j: int) -> dict:
        e, t = self.samples[j]
        c = self.config
        frames = np.clip(np.arange(t - c.obs_horizon + 1, t + 1), 0, None)
        steps = np.clip(np.arange(t, t + c.pred_horizon), None, len(self.actions[e]) - 1)
        item = {"images": self.images[e][frames].float() / 255.0, "state": self.states[e][frames],
                "actions": self.actions[e][steps], "instruction": self.instructions[e]}
        if self.wrist_images:
            item["wrist_images"] = self.wrist_images[e][frames].float() / 255.0
        if self.plans is not None:
            i = int(self.plan_index[j])
            item["plan"] = self.plans[max(i, 0)] if i >= 0 else torch.zeros_like(self.plans[0])
            item["has_plan"] = torch.tensor(i >= 0)
        return item

