"""Store references of the shipped checkpoints' outputs, for their regression test (tests/test_shipped.py).

For each task with a shipped pair (``roboflow4d.demo.SHIPPED``), two files in tests/data/:

- ``shipped_reference_TASK.safetensors``: one episode (seed 900, which no demo or evaluation uses) is
  collected and its flow samples made as the world model's recipe makes them; the first sample of its last
  atomic task (PushCube's one, the push; PickCube's carry) from its second frame on is stored (history
  frames, query points, the true flow) with the world model's plan on it as the loop plans it (sampling
  seed 0; snapped onto its goal reading where it reads one), and the policy's action chunk on that plan
  (seed 0) with its two observation steps.
- ``shipped_test_set_TASK.safetensors`` (``--test-set FLOWS``): 8 samples spread evenly over a sealed test
  flow file (the recipe's 30 demos from seed 30000), with each sample's horizon L2 as ``eval-flow`` measures
  it (no snapping, sampling seed 0) and the static baseline's: the test checks the model is still as
  accurate on them as when it was shipped.

Re-run only when a checkpoint is replaced on purpose.

usage: python scripts/shipped_reference.py --task PushCube-v1|PickCube-v1 [--test-set FLOWS.h5] [--out FILE]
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
from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.demo import SHIPPED, shipped_pair
from roboflow4d.evaluate.flow_metrics import flow_errors
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.policy.data import episode_state
from roboflow4d.policy.policy import FlowPolicy
from roboflow4d.recipes import recipe_of_task

ROOT = Path(__file__).parents[1]
SEED = 900
TEST_SAMPLES = 8


def reference_file(task: str, kind: str = "reference") -> Path:
    """tests/data/shipped_{kind}_{task}.safetensors, the task named as the checkpoints are (pushcube)."""
    return ROOT / "tests" / "data" / f"shipped_{kind}_{task.removesuffix('-v1').lower()}.safetensors"


def _instruction_bytes(text: str) -> np.ndarray:
    return np.frombuffer(text.encode(), dtype=np.uint8).copy()


def _uint8_history(images: torch.Tensor) -> np.ndarray:
    """(..., 3, H, W) floats in [0, 1] made of uint8 frames -> the frames, (..., H, W, 3) uint8."""
    return (images.movedim(-3, -1) * 255).round().to(torch.uint8).numpy()


def observation_reference(task: str, demos: Path, flows: Path) -> dict[str, np.ndarray]:
    """The first sample of the episode's last atomic task (from its second frame) and the shipped pair on it."""
    from roboflow4d.cli import main as cli

    recipe = recipe_of_task(task)
    if cli(["make-flows", "--demos", str(demos), "--out", str(flows), *recipe.flow_args]) != 0:
        raise SystemExit("make-flows failed")
    dataset = FlowDataset(flows, "all")
    with h5py.File(flows) as f:
        segments, starts = f["segment"][()][dataset.indices], f["start_t"][()][dataset.indices]
        # the policy observes the start frame and the one before it
        first = int(np.flatnonzero((segments == segments.max()) & (starts >= 1))[0])
    sample = dataset[first]
    world_model, policy_folder = shipped_pair(task)
    model = RoboFlow4D.from_pretrained(world_model)
    plan = model.plan(sample["images"][None], [sample["instruction"]], sample["query_uv"][None],
                      snap=SHIPPED[task].snap_goal, generator=torch.Generator().manual_seed(0))
    episode = read_episode(episode_files(demos)[0])
    t = int(sample["start_t"])
    rgb = episode.frames["rgb"][t - 1:t + 1]  # the policy's two steps
    state = torch.from_numpy(episode_state(episode)[t - 1:t + 1])[None]
    policy = FlowPolicy.from_pretrained(policy_folder)
    images = torch.from_numpy(rgb).permute(0, 3, 1, 2)[None].float() / 255.0
    chunk = policy.act({"images": images, "state": state}, plan[:, 0], generator=torch.Generator().manual_seed(0))
    return {"history": _uint8_history(sample["images"]), "query_uv": sample["query_uv"].numpy(),
            "flow": sample["flow"].numpy(), "rgb": rgb, "state": state[0].numpy(), "plan": plan[0, 0].numpy(),
            "chunk": chunk[0].numpy(), "instruction": _instruction_bytes(sample["instruction"])}


def test_set(task: str, flows: Path) -> dict[str, np.ndarray]:
    """:data:`TEST_SAMPLES` samples spread over the test split of ``flows`` and the shipped world model's
    horizon L2 on each (``eval-flow``'s: unsnapped plans, one batch, sampling seed 0), beside the static one."""
    dataset = FlowDataset(flows, "test")
    picks = np.linspace(0, len(dataset) - 1, TEST_SAMPLES).round().astype(int)
    batch = collate_samples([dataset[int(i)] for i in picks])
    if len(set(batch["instruction"])) != 1:
        raise SystemExit(f"{flows} holds more than one instruction; a shipped model plans one task")
    model = RoboFlow4D.from_pretrained(shipped_pair(task)[0])
    plan = model.plan(batch["images"], batch["instruction"], batch["query_uv"],
                      generator=torch.Generator().manual_seed(0))[:, 0]
    true = batch["flow"]
    static = true[:, :, :1].expand_as(true)
    return {"history": _uint8_history(batch["images"]), "query_uv": batch["query_uv"].numpy(),
            "flow": true.numpy(), "instruction": _instruction_bytes(batch["instruction"][0]),
            "horizon_l2": flow_errors(plan, true)["horizon_l2"].numpy(),
            "static_horizon_l2": flow_errors(static, true)["horizon_l2"].numpy()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, choices=sorted(SHIPPED))
    parser.add_argument("--test-set", type=Path, default=None, metavar="FLOWS",
                        help="store the test set from this sealed test flow file instead of the observation")
    parser.add_argument("--out", type=Path, default=None, help="default: the task's file in tests/data/")
    args = parser.parse_args()
    if args.test_set is not None:
        out = args.out or reference_file(args.task, "test_set")
        tensors = test_set(args.task, args.test_set)
    else:
        out = args.out or reference_file(args.task)
        with tempfile.TemporaryDirectory() as folder:
            demos = Path(folder) / "demos"
            report = collect(CollectConfig(env_id=args.task, num_demos=1, seed=SEED), demos, progress=False)
            print(report.summary())
            tensors = observation_reference(args.task, demos, Path(folder) / "flows.h5")
    # safetensors writes an array's buffer as it lies in memory: a transposed view would be stored transposed
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(out))
    print(f"{out}: " + ", ".join(f"{k} {v.shape}" for k, v in tensors.items()))


if __name__ == "__main__":
    main()
