"""``roboflow4d train-policy`` and ``eval-policy``: train a policy on demonstrations; held-out action error.

Flow sources (``--flow``): ``none`` (the base policy), ``oracle`` (ground-truth flows of the flow file) or
``model:DIR`` (plans of the frozen RoboFlow4D in DIR, computed once into ``OUT/plans.h5``). The training
loop is the world model's (:func:`roboflow4d.training.fit`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import tempfile
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from roboflow4d.data.dataset import collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import output_folder
from roboflow4d.model.encoders import byte_readable, check_told_apart, report_cut
from roboflow4d.policy.config import PolicyConfig
from roboflow4d.policy.data import PolicyDataset
from roboflow4d.policy.plans import cached_plans
from roboflow4d.policy.policy import FlowPolicy
from roboflow4d.training import TrainConfig, fit, record_run


@dataclasses.dataclass(frozen=True)
class FlowSource:
    kind: str  # "none", "oracle" or "model"
    model_dir: Path | None = None

    @classmethod
    def parse(cls, text: str) -> FlowSource:
        if text in ("none", "oracle"):
            return cls(text)
        if text.startswith("model:") and len(text) > len("model:"):
            return cls("model", Path(text[len("model:"):]).resolve())  # the real folder, for the record
        raise RoboFlow4DError(f"--flow must be none, oracle or model:DIR, got {text!r}")

    def __str__(self) -> str:
        return f"model:{self.model_dir}" if self.kind == "model" else self.kind


def _plans(source: FlowSource, flows: Path | None, out: Path, progress: bool):
    if source.kind == "model":
        return cached_plans(source.model_dir, flows, out / "plans.h5", progress=progress)
    return None


def policy_datasets(demos: list[Path], config: PolicyConfig, source: FlowSource, flows: Path | None, out: Path, *,
                    max_plan_age: int, seed: int, splits=("train", "val"), progress: bool = True):
    """The datasets of ``splits`` (a tuple), with the plans of ``source``."""
    if source.kind != "none" and flows is None:
        raise RoboFlow4DError(f"--flow {source} needs --flows FILE.h5 (the flow file of these demos)")
    plans = _plans(source, flows, out, progress)
    kwargs = dict(flows=flows if source.kind != "none" else None, plans=plans, max_plan_age=max_plan_age,
                  seed=seed, progress=progress)
    return tuple(PolicyDataset(demos, split, config, **kwargs) for split in splits)


def _demo_action_dim(demos: list[Path]) -> int:
    """The demos' action size (ManiSkill joint targets: 8; LIBERO end-effector deltas: 7), one for all folders."""
    from roboflow4d.data.episodes import episode_files, read_episode

    dims = {folder: int(read_episode(episode_files(folder)[0], images=False).actions.shape[1]) for folder in demos}
    if len(set(dims.values())) > 1:
        raise RoboFlow4DError("the demo folders have actions of different sizes ("
                              + ", ".join(f"{folder}: {dim}" for folder, dim in dims.items())
                              + "): train one policy per action space")
    return next(iter(dims.values()))


def demo_folders(demos: str | Path | list) -> list[Path]:
    """``--demos`` as a list of folders (a run record of one folder holds a string); two folders of one name
    are refused, since flow files name episodes by folder name."""
    folders = [Path(demos)] if isinstance(demos, str | Path) else [Path(d) for d in demos]
    names = [folder.name for folder in folders]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise RoboFlow4DError(f"two demo folders are named {twice[0]!r}: give each task's demos a folder of its own "
                              "name (flow files name episodes by folder)")
    return folders


def train_policy(demos: str | Path | list, out: str | Path, config: PolicyConfig, train: TrainConfig, *,
                 flow: str = "none", flows: str | Path | None = None, max_plan_age: int = 8,
                 progress: bool = True, stop_after: int | None = None) -> Path:
    source = FlowSource.parse(flow)
    out, demos = output_folder(out), demo_folders(demos)
    flows = Path(flows) if flows else None
    config = config.replace(use_flow=source.kind != "none", action_dim=_demo_action_dim(demos))
    train_set, val_set = policy_datasets(demos, config, source, flows, out, max_plan_age=max_plan_age,
                                         seed=train.seed, progress=progress)
    if config.use_flow:
        n, k = train_set.plans.shape[1:3]
        config = config.replace(num_points=int(n), num_keyframes=int(k))
    tasks = sorted(set(train_set.instructions))
    if len(tasks) > 1 and not config.use_language:
        raise RoboFlow4DError(f"the demos hold {len(tasks)} tasks' instructions (e.g. {tasks[0]!r}): a multi-task "
                              "policy reads its instruction, train it with --set use_language=true")
    if config.use_language:
        read = functools.partial(byte_readable, max_length=config.text_max_length)
        check_told_apart(train_set.instructions, read, "policy")
        report_cut(train_set.instructions, read, "policy")
    run = {"policy": dataclasses.asdict(config), "train": dataclasses.asdict(train), "flow": str(source),
           "demos": [str(d) for d in demos], "flows": str(flows) if flows else None, "max_plan_age": max_plan_age}
    record_run(out, run, "policy", train)
    torch.manual_seed(train.seed)
    policy = FlowPolicy(config)
    policy.trained_on = {"instructions": sorted(set(train_set.instructions))}
    policy.set_statistics(train_set.action_range(), train_set.state_range(),
                          *((train_set.flow_mean, train_set.flow_std) if config.use_flow else ()))
    return fit(policy, train_set, val_set, out, train, desc="train-policy", progress=progress,
               stop_after=stop_after)


def evaluate_policy(policy_dir: str | Path, *, progress: bool = True, max_samples: int | None = None,
                    seed: int = 0, batch_size: int = 64, steps: int | None = None,
                    spacing: str | None = None) -> dict:
    """Held-out action error of a trained policy run folder (the one ``train-policy --out`` wrote).

    ``mse``: mean squared error of the executed part of each predicted chunk against the demonstration, in the
    normalised action space ([-1, 1] per dimension), so that joints and gripper weigh alike; ``mse_full``
    the same over the whole predicted horizon. The validation samples and their plans are those of training.
    ``steps`` and ``spacing`` override the policy's sampler settings.
    """
    run_dir = Path(policy_dir)
    if not (run_dir / "model" / "policy_config.json").is_file() or not (run_dir / "train_config.json").is_file():
        what = ("a policy folder without its training data" if (run_dir / "policy_config.json").is_file()
                else "not a train-policy run folder")
        raise RoboFlow4DError(f"{run_dir} is {what}: eval-policy reads a train-policy --out folder (its model/ and "
                              f"the demos it names); run a policy in the closed loop with `roboflow4d eval --policy "
                              f"{run_dir}`")
    run = json.loads((run_dir / "train_config.json").read_text())
    policy = FlowPolicy.from_pretrained(run_dir / "model")
    policy.set_sampling(steps, spacing)
    source = FlowSource.parse(run["flow"])
    flows = Path(run["flows"]) if run["flows"] else None
    with contextlib.ExitStack() as stack:
        # the plans training cached in the run folder; made again elsewhere when gone: the run is only read
        plans_dir = run_dir if (run_dir / "plans.h5").exists() else Path(stack.enter_context(
            tempfile.TemporaryDirectory(prefix="eval-policy-plans-")))
        (val_set,) = policy_datasets(demo_folders(run["demos"]), policy.config, source, flows, plans_dir,
                                     splits=("val",), max_plan_age=run["max_plan_age"], seed=run["train"]["seed"],
                                     progress=progress)
        return _action_errors(policy, val_set, source, max_samples, seed, batch_size, progress)


def _action_errors(policy: FlowPolicy, val_set, source: FlowSource, max_samples: int | None, seed: int,
                   batch_size: int, progress: bool) -> dict:
    """:func:`evaluate_policy`'s numbers on ``val_set``."""
    from tqdm import tqdm

    loader = DataLoader(val_set, batch_size=batch_size, collate_fn=collate_samples, shuffle=False)
    g = torch.Generator().manual_seed(seed)
    h = policy.config.action_horizon
    sums, count = {"mse": 0.0, "mse_full": 0.0}, 0
    for batch in tqdm(loader, desc="eval-policy", disable=not progress):
        if max_samples is not None:
            if count >= max_samples:
                break
            batch = {k: v[: max_samples - count] for k, v in batch.items()}
        with torch.inference_mode():  # steps without a plan get the no-plan token, as the loop's fallback does
            cond = policy.condition(batch["images"], batch["state"], batch["instruction"], batch.get("plan"),
                                    batch.get("has_plan"), batch.get("wrist_images"))
        pred = policy.predict_from_condition(cond, generator=g)
        err = (policy.actions.normalise(pred) - policy.actions.normalise(batch["actions"])) ** 2
        sums["mse"] += err[:, :h].mean((1, 2)).sum().item()
        sums["mse_full"] += err.mean((1, 2)).sum().item()
        count += len(pred)
    return {**{k: v / count for k, v in sums.items()}, "samples": count, "flow": str(source),
            "policy": policy.config.denoiser, "seed": seed, "sample_steps": policy.config.diffusion.sample_steps,
            "timestep_spacing": policy.config.diffusion.timestep_spacing}
