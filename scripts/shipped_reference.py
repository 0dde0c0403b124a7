"""Store a reference observation and the shipped checkpoints' outputs on it, for their regression test.

PushCube-v1: one episode (a seed no demo or evaluation uses) is collected; at frame T its two history
frames and the policy's state are stored, with the shipped world model's plan (sampling seed 0) and the
shipped policy's action chunk on that plan (seed 0). PickCube-v1 (``--task PickCube-v1``): one episode's
flow samples are made as the `pick-goal` recipe makes them, and a sample of its carry is stored (history
frames, query points, the true flow), with the world model's plan snapped onto its goal reading, as the loop
plans, and the policy's chunk on it. tests/test_shipped.py checks that the checkpoints still give these
outputs, and how far the stored plans are from the truth. Re-run only when a checkpoint is replaced on
purpose.

usage: python scripts/shipped_reference.py [--task PushCube-v1|PickCube-v1] [--out FILE.safetensors]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import h5py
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
OUT = {"PushCube-v1": ROOT / "tests" / "data" / "shipped_reference.safetensors",
       "PickCube-v1": ROOT / "tests" / "data" / "shipped_reference_pickcube.safetensors"}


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


def pickcube_reference(demos: Path, flows: Path) -> dict[str, np.ndarray]:
    """The first carry sample of the episode's `pick-goal` flow samples and the shipped PickCube pair on it."""
    from roboflow4d.cli import main as cli
    from roboflow4d.data.dataset import FlowDataset
    from roboflow4d.recipes import get_recipe

    if cli(["make-flows", "--demos", str(demos), "--out", str(flows), *get_recipe("pick-goal").flow_args]) != 0:
        raise SystemExit("make-flows failed")
    dataset = FlowDataset(flows, "train")
    with h5py.File(flows) as f:
        carry = int(np.flatnonzero(f["segment"][()][dataset.indices] == 1)[0])
    sample = dataset[carry]
    model = RoboFlow4D.from_pretrained(ROOT / "checkpoints" / "pickcube-pick-goal")
    plan = model.plan(sample["images"][None], [sample["instruction"]], sample["query_uv"][None], snap=True,
                      generator=torch.Generator().manual_seed(0))
    episode = read_episode(episode_files(demos)[0])
    t = int(sample["start_t"])
    rgb = episode.frames["rgb"][t - 1:t + 1]  # the policy's two steps
    state = torch.from_numpy(episode_state(episode)[t - 1:t + 1])[None]
    policy = FlowPolicy.from_pretrained(ROOT / "checkpoints" / "pickcube-dit-cpu-tiny")
    images = torch.from_numpy(rgb).permute(0, 3, 1, 2)[None].float() / 255.0
    chunk = policy.act({"images": images, "state": state}, plan[:, 0], generator=torch.Generator().manual_seed(0))
    history = (sample["images"].permute(0, 2, 3, 1) * 255).round().to(torch.uint8)
    return {"history": history.numpy(), "query_uv": sample["query_uv"].numpy(), "flow": sample["flow"].numpy(),
            "rgb": rgb, "state": state[0].numpy(), "plan": plan[0, 0].numpy(), "chunk": chunk[0].numpy(),
            "instruction": np.frombuffer(sample["instruction"].encode(), dtype=np.uint8).copy()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PushCube-v1", choices=sorted(OUT))
    parser.add_argument("--out", type=Path, default=None, help="default: the task's file in tests/data/")
    args = parser.parse_args()
    out = args.out or OUT[args.task]
    with tempfile.TemporaryDirectory() as folder:
        demos = Path(folder) / "demos"
        report = collect(CollectConfig(env_id=args.task, num_demos=1, seed=SEED), demos, progress=False)
        print(report.summary())
        if args.task == "PushCube-v1":
            tensors = reference(episode_files(demos)[0])
        else:
            tensors = pickcube_reference(demos, Path(folder) / "flows.h5")
    # safetensors writes an array's buffer as it lies in memory: a transposed view would be stored transposed
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(out))
    print(f"reference in {out}: " + ", ".join(f"{k} {v.shape}" for k, v in tensors.items()))


if __name__ == "__main__":
    main()
