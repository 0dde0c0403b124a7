"""Resumable training state in safetensors + JSON (no pickle): optimizer, scheduler, EMA, RNG, step."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from roboflow4d.fileio import atomic_path


def _flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, scalars = {}, {}
    for index, per_param in state["state"].items():
        for name, value in per_param.items():
            key = f"{index}.{name}"
            if torch.is_tensor(value):
                tensors[key] = value.detach().clone().contiguous()
            else:
                scalars[key] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, value in [*tensors.items(), *meta["scalars"].items()]:
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def save_training_state(folder: Path, *, model: torch.nn.Module, ema: dict[str, torch.Tensor],
                        optimizer: torch.optim.Optimizer, lr_scheduler, step: int,
                        generator: torch.Generator, extra: dict) -> None:
    """Write every piece to a temporary name first; ``state.json`` goes last and marks the state complete."""
    folder.mkdir(parents=True, exist_ok=True)
    opt_tensors, opt_meta = _flatten_optimizer(optimizer.state_dict())
    pieces = {
        "model.safetensors": {k: v.detach().contiguous() for k, v in model.state_dict().items()},
        "ema.safetensors": {k: v.contiguous() for k, v in ema.items()},
        "optimizer.safetensors": opt_tensors,
        "rng.safetensors": {"torch": torch.get_rng_state(), "loss": generator.get_state()},
    }
    for name, tensors in pieces.items():
        with atomic_path(folder / name) as tmp:
            save_file(tensors, str(tmp))
    with atomic_path(folder / "state.json") as tmp:
        tmp.write_text(json.dumps({"step": step, "optimizer": opt_meta, "lr_scheduler": lr_scheduler.state_dict(),
                                   **extra}, indent=1))


def load_training_state(folder: Path, *, model: torch.nn.Module, ema: dict[str, torch.Tensor],
                        optimizer: torch.optim.Optimizer, lr_scheduler, generator: torch.Generator) -> dict:
    meta = json.loads((folder / "state.json").read_text())
    model.load_state_dict(load_file(str(folder / "model.safetensors")))
    for k, v in load_file(str(folder / "ema.safetensors")).items():
        ema[k].copy_(v)
    optimizer.load_state_dict(_unflatten_optimizer(load_file(str(folder / "optimizer.safetensors")),
                                                   meta["optimizer"]))
    lr_scheduler.load_state_dict(meta["lr_scheduler"])
    rng = load_file(str(folder / "rng.safetensors"))
    torch.set_rng_state(rng["torch"])
    generator.set_state(rng["loss"])
    return meta
