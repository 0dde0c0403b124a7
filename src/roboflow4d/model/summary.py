"""Parameter counts by module, as `roboflow4d info` prints them."""

from __future__ import annotations

from torch import nn

from roboflow4d.model.roboflow4d import RoboFlow4D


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
