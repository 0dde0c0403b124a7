"""The training loop shared by the world model and the policies.

AdamW with linear warm-up and cosine decay, EMA of the weights, gradient clipping, mixed precision where the
device supports it, and ``accelerate`` so the same command runs on one CPU or many GPUs (``accelerate
launch``). A run folder holds ``train_config.json`` (written by the caller), ``metrics.jsonl``,
``checkpoint/`` (the resumable state, written atomically every ``save_every`` steps) and ``model/`` (the EMA
weights, saved with the model's own ``save_pretrained``). Killed and re-run with the same arguments,
training resumes from the checkpoint and ends where an uninterrupted run would: data order and noise come
from seeded generators that are part of the state.

A trainable model needs ``loss(batch, generator) -> {"total": ..., ...}`` and ``save_pretrained(folder)``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from roboflow4d.checkpoint import current_state, load_training_state, save_training_state
from roboflow4d.data.dataset import collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import to_jsonable, write_json


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    ema_decay: float = 0.999
    grad_clip: float = 1.0
    eval_every: int = 500
    save_every: int = 250
    log_every: int = 25
    seed: int = 0
    mixed_precision: str = "auto"  # "auto": bf16 on CUDA, none on CPU; or "no", "bf16", "fp16"
    num_workers: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise RoboFlow4DError("--steps and --batch-size must be >= 1")
        if min(self.save_every, self.eval_every, self.log_every) < 1:
            raise RoboFlow4DError("--save-every (and the eval and log intervals) must be >= 1 step")


# what only changes how often a run logs, validates, saves or loads data: a resumed run may change these
_SCHEDULE_ONLY = ("eval_every", "save_every", "log_every", "num_workers")


def check_resumable(out: Path, saved_train: dict, config: TrainConfig) -> None:
    """Refuse to resume the run in ``out`` (trained with ``saved_train``, its ``train_config.json`` entry)
    with training settings that would lead elsewhere than the uninterrupted run: a resumed run must end
    where that one would."""
    if current_state(out / "checkpoint") is None:
        return
    now = dataclasses.asdict(config)
    changed = [f"{k} {saved_train.get(k)!r} -> {v!r}" for k, v in now.items()
               if k not in _SCHEDULE_ONLY and saved_train.get(k) != v]
    if changed:
        raise RoboFlow4DError(f"{out} holds a run trained with other settings ({', '.join(changed)}): resume it "
                              "with its own settings, or use another --out")


def record_run(out: Path, run: dict, kind: str, config: TrainConfig) -> None:
    """Write ``run`` (with ``run[kind]`` the model's config and ``run["train"]`` the training settings) as
    ``out/train_config.json``, after refusing a folder that holds a run of another ``kind`` config, or one
    it would resume with other training settings."""
    saved = out / "train_config.json"
    if saved.exists():
        previous = json.loads(saved.read_text())
        if previous[kind] != to_jsonable(run[kind]):
            raise RoboFlow4DError(f"{out} holds a run with another {kind} config: use another --out")
        check_resumable(out, previous["train"], config)
        if current_state(out / "checkpoint") is not None:  # what it trains on must be what it trained on
            now = {k: v for k, v in to_jsonable(run).items() if k not in (kind, "train")}
            differ = [f"--{k.replace('_', '-')} {previous.get(k)!r}, now {v!r}" for k, v in now.items()
                      if previous.get(k) != v]
            if differ:
                raise RoboFlow4DError(f"{out} holds a run trained on other inputs ({'; '.join(differ)}): resume it "
                                      "with its own, or use another --out")
    write_json(saved, run)


def _batches(dataset: Dataset, config: TrainConfig, start_step: int):
    """Batches for steps start_step, start_step+1, ...; epoch e is a permutation seeded by (seed, e)."""
    per_epoch = max(len(dataset) // config.batch_size, 1)
    step = start_step
    while True:
        epoch, offset = divmod(step, per_epoch)
        order = np.random.default_rng([config.seed, epoch]).permutation(len(dataset))
        if hasattr(dataset, "set_epoch"):  # what an item holds may change with the epoch (seeded by it)
            dataset.set_epoch(epoch)
        sampler = order[offset * config.batch_size:per_epoch * config.batch_size].tolist() or order.tolist()
        loader = DataLoader(dataset, batch_size=config.batch_size, sampler=sampler, collate_fn=collate_samples,
                            num_workers=config.num_workers, drop_last=len(dataset) >= config.batch_size)
        for batch in loader:
            yield batch
            step += 1


def _lr_lambda(config: TrainConfig):
    def factor(step: int) -> float:
        if step < config.warmup:
            return (step + 1) / config.warmup
        progress = (step - config.warmup) / max(config.steps - config.warmup, 1)
        return 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return factor


def validate(model: torch.nn.Module, dataset: Dataset, *, batches: int = 4, batch_size: int = 32,
             seed: int = 0) -> dict[str, float]:
    """Validation loss on fixed noise: comparable between evaluations."""
    model.eval()
    g = torch.Generator().manual_seed(seed)
    totals: dict[str, float] = {}
    loader = DataLoader(dataset, batch_size=batch_size, collate_fn=collate_samples, shuffle=False)
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if i == batches:
                break
            for k, v in model.loss(batch, generator=g).items():
                totals[k] = totals.get(k, 0.0) + v.item()
    model.train()
    return {f"val_{k}": v / min(batches, len(loader)) for k, v in totals.items()}


def fit(model: torch.nn.Module, train_set: Dataset, val_set: Dataset | None, out: str | Path,
        config: TrainConfig, *, desc: str = "train", progress: bool = True,
        stop_after: int | None = None) -> Path:
    """Train ``model`` (or resume its run in ``out``); saves the EMA weights to ``out/model`` at the end.

    ``stop_after`` ends early (for tests of resumption). Returns the model folder."""
    from accelerate import Accelerator

    out = Path(out)
    precision = config.mixed_precision
    if precision == "auto":
        precision = "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "no"
    accelerator = Accelerator(mixed_precision=precision)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    lr_scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(config))
    ema = {k: v.detach().clone().float() for k, v in model.state_dict().items()}
    generator = torch.Generator().manual_seed(config.seed + 1)
    step = 0
    checkpoint = out / "checkpoint"
    if (state := current_state(checkpoint)) is not None:
        step = load_training_state(state, model=model, ema=ema, optimizer=optimizer,
                                   lr_scheduler=lr_scheduler, generator=generator)["step"]
    prepared, optimizer = accelerator.prepare(model, optimizer)
    raw = accelerator.unwrap_model(prepared)
    log = out / "metrics.jsonl"
    if log.exists():  # drop what was logged after the checkpoint we resume from
        kept = [line for line in log.read_text().splitlines() if json.loads(line)["step"] <= step]
        log.write_text("".join(line + "\n" for line in kept))
    bar = tqdm(total=config.steps, initial=step, desc=desc, disable=not progress)
    started = time.perf_counter()
    batches = _batches(train_set, config, step)
    saved = step  # the step of the state a re-run resumes from
    try:
        while step < config.steps and (stop_after is None or step < stop_after):
            batch = next(batches)
            batch = {k: v.to(accelerator.device) if torch.is_tensor(v) else v for k, v in batch.items()}
            losses = raw.loss(batch, generator=generator)
            optimizer.zero_grad(set_to_none=True)
            accelerator.backward(losses["total"])
            grad_norm = accelerator.clip_grad_norm_(params, config.grad_clip)
            optimizer.step()
            lr_scheduler.step()
            step += 1
            decay = min(config.ema_decay, (1 + step) / (10 + step))  # EMA warm-up: early weights fade fast
            with torch.no_grad():
                for k, v in raw.state_dict().items():
                    if v.dtype.is_floating_point:
                        ema[k].mul_(decay).add_(v.float(), alpha=1 - decay)
                    else:
                        ema[k].copy_(v)
            bar.update(1)
            if step % config.log_every == 0 or step == config.steps:
                record = {"step": step, "lr": lr_scheduler.get_last_lr()[0], "grad_norm": float(grad_norm),
                          "seconds": round(time.perf_counter() - started, 2),
                          **{k: round(v.item(), 6) for k, v in losses.items()}}
                if val_set is not None and (step % config.eval_every == 0 or step == config.steps):
                    record.update(validate(raw, val_set, seed=config.seed))
                with log.open("a") as f:
                    f.write(json.dumps(record) + "\n")
                bar.set_postfix(loss=f"{record['total']:.4f}")
            if step % config.save_every == 0 or step == config.steps:
                save_training_state(checkpoint, model=raw, ema=ema, optimizer=optimizer, lr_scheduler=lr_scheduler,
                                    step=step, generator=generator, extra={"data_seed": config.seed})
                saved = step
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM under the command line
        bar.close()
        where = f"step {saved} in {checkpoint}" if saved else "the start (no checkpoint was saved yet)"
        print(f"\nstopped at step {step}; a re-run of the same command resumes from {where}", file=sys.stderr)
        raise
    bar.close()
    final = copy.deepcopy(raw).cpu()
    final.load_state_dict({k: v.to(final.state_dict()[k].dtype) for k, v in ema.items()})
    final.save_pretrained(out / "model")
    return out / "model"
