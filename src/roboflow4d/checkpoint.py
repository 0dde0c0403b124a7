"""Weights and resumable training state in safetensors + JSON (no pickle).

- :func:`load_weights_strict`: a model folder's tensors must match the model its config builds, key for key
  and shape for shape, or the folder is refused with a message naming the differences;
- :func:`save_training_state` / :func:`load_training_state`: optimizer, scheduler, EMA, RNG and step. Each
  save is a folder of its own (``checkpoint/step-000300``), complete before the file ``checkpoint/current``
  is switched to it (an atomic rename) and the earlier one removed; :func:`current_state` reads that file.
  A save interrupted at any point leaves the previous state current, never a mix of two steps.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path

TRAINED_ON = "trained_on"  # the key of a model folder's JSON naming the instructions it was trained on


def save_model_folder(folder: str | Path, model: torch.nn.Module, meta: dict, *, weights_name: str,
                      config_name: str) -> None:
    """A model folder: its tensors (safetensors) and ``meta`` (JSON: the config that rebuilds it), atomically.
    A model's ``trained_on`` (``{"instructions": [...]}``, set by training) is saved beside: evaluation checks it
    against the task it runs (:func:`roboflow4d.evaluate.compatibility.check_loop_models`)."""
    folder = Path(folder)
    if getattr(model, "trained_on", None):
        meta = {**meta, TRAINED_ON: model.trained_on}
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(folder / weights_name) as tmp:
        save_file(state, str(tmp), metadata={"format": "pt"})
    with atomic_path(folder / config_name) as tmp:
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str))


def read_model_meta(folder: str | Path, *, weights_name: str, config_name: str, what: str) -> dict:
    """The JSON of a model folder written by :func:`save_model_folder`; a clear error when it is not one."""
    folder = Path(folder)
    for name in (config_name, weights_name):
        if not (folder / name).is_file():
            raise RoboFlow4DError(f"{folder} is not a {what} folder: {name} is missing")
    try:
        return json.loads((folder / config_name).read_text())
    except json.JSONDecodeError as err:
        raise RoboFlow4DError(f"{folder / config_name} is not valid JSON ({err}); save the {what} again") from err


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """A safetensors file's tensors; a file that is cut short or not safetensors is a one-line error."""
    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as err:
        raise RoboFlow4DError(f"{path} is not a readable safetensors file ({err}): copied only in part? "
                              "Copy or save it again") from err


def load_weights_strict(model: torch.nn.Module, weights: Path, config_name: str = "config.json",
                        rename=None) -> None:
    """Load ``weights`` into ``model``; refuse, naming the keys, when they do not match the model exactly.
    ``rename``: a function of the state dict that gives older files' tensors their current names."""
    state = read_tensors(weights)
    if rename is not None:
        state = rename(state)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or mismatched:
        parts = [f"{label}: {', '.join(keys[:5])}{' ...' if len(keys) > 5 else ''}"
                 for label, keys in (("missing", missing), ("unexpected", unexpected),
                                     ("wrong shape", mismatched)) if keys]
        raise RoboFlow4DError(f"{weights.parent}: {weights.name} does not match {config_name} "
                              f"({'; '.join(parts)}); save config and weights together with save_pretrained")
    model.load_state_dict(state)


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


def current_state(checkpoint: Path) -> Path | None:
    """The folder of the last complete save under ``checkpoint`` (None: nothing to resume from). A folder
    written before saves had folders of their own (``checkpoint/state.json``) is its own state."""
    pointer = checkpoint / "current"
    if pointer.is_file():
        folder = checkpoint / pointer.read_text().strip()
        if not (folder / "state.json").is_file():
            raise RoboFlow4DError(f"{pointer} names {folder.name}, which is not a complete checkpoint; "
                                  "delete the checkpoint folder to train from the start")
        return folder
    return checkpoint if (checkpoint / "state.json").is_file() else None


def save_training_state(checkpoint: Path, *, model: torch.nn.Module, ema: dict[str, torch.Tensor],
                        optimizer: torch.optim.Optimizer, lr_scheduler, step: int,
                        generator: torch.Generator, extra: dict) -> Path:
    """Save into a new folder ``checkpoint/step-N``, then make it the current state (module docstring)."""
    folder = checkpoint / f"step-{step:06d}"
    if folder.exists():  # a save of this step that was interrupted before it became current
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    opt_tensors, opt_meta = _flatten_optimizer(optimizer.state_dict())
    pieces = {
        "model.safetensors": {k: v.detach().contiguous() for k, v in model.state_dict().items()},
        "ema.safetensors": {k: v.contiguous() for k, v in ema.items()},
        "optimizer.safetensors": opt_tensors,
        "rng.safetensors": {"torch": torch.get_rng_state(), "loss": generator.get_state()},
    }
    for name, tensors in pieces.items():
        save_file(tensors, str(folder / name))
    (folder / "state.json").write_text(json.dumps({"step": step, "optimizer": opt_meta,
                                                   "lr_scheduler": lr_scheduler.state_dict(), **extra}, indent=1))
    with atomic_path(checkpoint / "current") as tmp:
        tmp.write_text(folder.name)
    for earlier in checkpoint.iterdir():  # what the switch made stale: earlier saves, a pre-folder state
        if earlier.name != folder.name and earlier.name != "current":
            shutil.rmtree(earlier) if earlier.is_dir() else earlier.unlink()
    return folder


def load_training_state(folder: Path, *, model: torch.nn.Module, ema: dict[str, torch.Tensor],
                        optimizer: torch.optim.Optimizer, lr_scheduler, generator: torch.Generator) -> dict:
    meta = json.loads((folder / "state.json").read_text())
    model.load_state_dict(read_tensors(folder / "model.safetensors"))
    for k, v in read_tensors(folder / "ema.safetensors").items():
        ema[k].copy_(v)
    optimizer.load_state_dict(_unflatten_optimizer(read_tensors(folder / "optimizer.safetensors"),
                                                   meta["optimizer"]))
    lr_scheduler.load_state_dict(meta["lr_scheduler"])
    rng = read_tensors(folder / "rng.safetensors")
    torch.set_rng_state(rng["torch"])
    generator.set_state(rng["loss"])
    return meta
