"""The fast planning path: what a planner in a control loop turns on once, after loading.

- Text features are cached per instruction (an episode repeats one instruction, so the text tower runs once).
- The tensor-only encoder (:meth:`RoboFlow4D.encode_visual`) and the FlowDiT are compiled by ``torch.compile``
  (inductor) with the weights frozen into the graph as constants. On the CPU the generated code also runs
  without Python between its kernels (``cpp_wrapper``); on CUDA the graphs are replayed (CUDA graphs).

On the 2-core CPU of docs/results/speed.md this takes a cpu-tiny plan from ~14 ms to under 10 ms, at the
price of ~1 minute of compilation at the first plan of each input shape. The outputs match the eager model
to float32 rounding (tests/test_fast.py). The weights must not change afterwards: frozen graphs would not
see it, so this is for inference only and the model is put in eval mode without gradients.
"""

from __future__ import annotations

import torch

from roboflow4d.model.roboflow4d import RoboFlow4D


def compile_options(device: torch.device | str) -> dict:
    """inductor options for inference on ``device``."""
    if torch.device(device).type == "cuda":
        return {"freezing": True, "triton.cudagraphs": True}
    return {"freezing": True, "cpp_wrapper": True}


def optimise_for_planning(model: RoboFlow4D, *, compile: bool = True, cache_text: bool = True) -> RoboFlow4D:
    """Turn on the fast path in place (see the module docstring) and return the model. Saving still works:
    the compiled functions wrap the same modules, so the state dict is unchanged."""
    model.eval().requires_grad_(False)
    model.cache_text(cache_text)
    if compile:
        options = compile_options(next(model.parameters()).device)
        # (the resize to the model's input size stays outside, in eager mode: cpp_wrapper code with the
        # antialiased interpolation fails from its second call on in torch 2.13)
        model.encode_visual = torch.compile(model.encode_visual, dynamic=False, options=options)
        model.dit.compile(dynamic=False, options=options)
    return model


def optimise_for_acting(policy) -> object:
    """The same for a :class:`~roboflow4d.policy.policy.FlowPolicy`: its image encoder, flow encoder and
    denoiser compiled with frozen weights (the byte text encoder is a single embedding lookup)."""
    policy.eval().requires_grad_(False)
    options = compile_options(next(policy.parameters()).device)
    plain = {k: v for k, v in options.items() if k != "cpp_wrapper"}
    policy.image.compile(dynamic=False, options=plain)
    if policy.flow is not None:
        policy.flow.compile(dynamic=False, options=plain)
    policy.denoiser.compile(dynamic=False, options=options)
    return policy
