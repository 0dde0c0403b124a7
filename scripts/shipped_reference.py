"""Store a reference observation and the shipped checkpoints' outputs on it, for their regression test.

One PushCube-v1 episode (a seed no demo or evaluation uses) is collected; at frame T its two history frames,
the query points the planner would choose, and the policy's state are stored, with the shipped world
model's plan (sampling seed 0) and the shipped policy's action chunk on that plan (seed 0).
tests/test_shipped.py checks that the checkpoints still give these outputs. Re-run only when a checkpoint is
replaced on purpose.

usage: python scripts/shipped_reference.py [--out tests/data/shipped_reference.safetensors]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file

from roboflow4d.config import CollectConfig
from roboflow4d.data.collect import collect
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.policy.data import episode_state
from roboflow4d.policy.policy import FlowPolicy

ROOT = Path(__file__).parents[1]
SEED, FRAME = 900, 20


def reference(episode_path: Path) -> dict[str, np.ndarray]:
    episode = read_episode(episode_path)
    rgb = episode.frames["rgb"][FRAME - 1:FRAME + 1]  # (2, H, W, 3) uint8
    images = torch.from_numpy(rgb).permute(0, 3, 1, 2)[None].float() / 255.0
    model = RoboFlow4D.from_pretrained(ROOT / "checkpoints" / "pushcube-cpu-tiny")
    plan = model.plan(images, [episode.instruction], generator=torch.Generator().manual_seed(0))
    policy = FlowPolicy.from_pretrained(ROOT / "checkpoints" / "pushcube-dp-cpu-tiny")
    state = torch.from_numpy(episode_state(episode)[FRAME - 1:FRAME + 1])[None]
    chunk = policy.act({"images": images, "state": state}, plan[:, 0], generator=torch.Generator().manual_seed(0))
    return {"rgb": rgb, "state": state[0].numpy(), "plan": plan[0, 0].numpy(), "chunk": chunk[0].numpy(),
            "instruction": np.frombuffer(episode.instruction.encode(), dtype=np.uint8).copy()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "tests" / "data" / "shipped_reference.safetensors")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        report = collect(CollectConfig(env_id="PushCube-v1", num_demos=1, seed=SEED), folder, progress=False)
        print(report.summary())
        tensors = reference(episode_files(folder)[0])
    # safetensors writes an array's buffer as it lies in memory: a transposed view would be stored transposed
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(args.out))
    print(f"reference in {args.out}: " + ", ".join(f"{k} {v.shape}" for k, v in tensors.items()))


if __name__ == "__main__":
    main()
