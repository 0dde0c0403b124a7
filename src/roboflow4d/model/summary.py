"""Parameter counts by module, as `roboflow4d info` prints them."""

from __future__ import annotations

import torch
from torch import nn

from roboflow4d.model.config import ModelConfig
from roboflow4d.model.roboflow4d import RoboFlow4D

PAPER_PARAMETERS = 759_609_095  # the authors' release, counted with random weights


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(model: RoboFlow4D) -> list[tuple[str, int]]:
    """Parameter counts by module, as `roboflow4d info` prints them."""
    obs = model.observation
    rows = [
        ("DINOv2 (local patch tokens)", count_parameters(obs.dinov2)),
        ("SigLIP (global image + text)", count_parameters(obs.siglip)),
        ("projections + context tokens", count_parameters(obs) - count_parameters(obs.dinov2)
         - count_parameters(obs.siglip)),
        ("point encoder", count_parameters(model.points)),
        ("3D perceiver + align head", count_parameters(model.perceiver)),
        ("FlowDiT: adaLN modulators", sum(count_parameters(b.modulation) for b in model.dit.blocks)
         + count_parameters(model.dit.out_modulation)),
        ("FlowDiT: the rest", count_parameters(model.dit) - sum(count_parameters(b.modulation)
                                                               for b in model.dit.blocks)
         - count_parameters(model.dit.out_modulation)),
        ("null condition", model.null_cond.numel() + model.null_memory.numel()),
    ]
    if model.patch_memory is not None:
        rows.insert(4, ("patch memory (positions)", count_parameters(model.patch_memory)))
    if model.goal is not None:
        reading = model.goal.pointer if model.goal.pointer is not None else model.goal.reader
        rows.insert(4, ("goal: " + ("pointer" if model.goal.pointer is not None else "reader"),
                        count_parameters(reading)))
        rows.insert(4, ("goal: table keypoints", count_parameters(model.goal.keypoints)))
    return rows


def describe(config: ModelConfig, title: str, *, compare_to_paper: bool = False) -> str:
    """The parameter table of a model of ``config`` as text (`roboflow4d info`), counted without allocating
    the weights; with ``compare_to_paper``, the total beside the authors' release."""
    with torch.device("meta"):
        model = RoboFlow4D(config)
    rows = parameter_table(model)
    total = sum(n for _, n in rows)
    lines = [title, *(f"  {name:32s} {n / 1e6:9.2f} M" for name, n in rows), f"  {'total':32s} {total / 1e6:9.2f} M"]
    if compare_to_paper:
        lines.append(f"  the paper: 0.76B ({PAPER_PARAMETERS / 1e6:.1f} M in the authors' release); this preset "
                     f"{(total / PAPER_PARAMETERS - 1) * 100:+.1f}%")
    return "\n".join(lines)
