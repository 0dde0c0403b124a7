"""``roboflow4d plan``: one flow plan for one observation read from image files."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import output_file, write_json
from roboflow4d.model.plan_request import ModelSpec, PlanRequest, instruction_warning
from roboflow4d.model.roboflow4d import RoboFlow4D


def load_image(path: str | Path) -> torch.Tensor:
    """An RGB image file -> (3, H, W) float32 in [0, 1]."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            array = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (OSError, ValueError) as err:
        raise RoboFlow4DError(f"cannot read image {path}: {err}") from err
    return torch.from_numpy(array).permute(2, 0, 1)


def load_points(path: str | Path, num_points: int, image_size: tuple[int, int] | None = None) -> torch.Tensor:
    """Query points (N, 2) in pixels from a JSON list of [u, v] pairs or a .npy array; with ``image_size``
    (height, width) each must lie on the image."""
    path = Path(path)
    try:
        points = np.load(path) if path.suffix == ".npy" else np.asarray(json.loads(path.read_text()), np.float32)
    except (OSError, ValueError) as err:
        raise RoboFlow4DError(f"cannot read query points {path}: {err}") from err
    if points.ndim != 2 or points.shape[1] != 2 or not np.isfinite(points).all():
        raise RoboFlow4DError(f"{path}: query points must be a finite (N, 2) list of pixel [u, v], got {points.shape}")
    if len(points) != num_points:
        raise RoboFlow4DError(f"{path}: the model plans for {num_points} points, the file has {len(points)}")
    if image_size is not None:
        h, w = image_size
        outside = np.flatnonzero((points[:, 0] < 0) | (points[:, 0] >= w) | (points[:, 1] < 0) | (points[:, 1] >= h))
        if len(outside):
            u, v = points[outside[0]]
            raise RoboFlow4DError(f"{path}: point {outside[0]} ({u:g}, {v:g}) and {len(outside) - 1} more lie outside "
                                  f"the {w}x{h} image; points are pixel [u, v] with 0 <= u < {w}, 0 <= v < {h}")
    return torch.from_numpy(points.astype(np.float32))


def refuse_empty(instruction: str) -> None:
    if not instruction.strip():
        raise RoboFlow4DError("the instruction is empty: give the task in words, e.g. --instruction 'pick up the "
                              "red cube'")


def check_instruction(model: RoboFlow4D, instruction: str) -> str | None:
    """Refuse an empty instruction; a warning (None: none) when it is longer than the model reads, unless the
    model was trained on that very instruction (it learned from the same cut)."""
    refuse_empty(instruction)
    return instruction_warning(model, instruction)


def model_history(frames: list, n: int, first_frame: bool = False) -> list:
    """The n frames a model reads from an episode's frames so far (oldest first, the current last), as in
    training: the most recent n, the oldest repeated while there are fewer; with ``first_frame`` (a model
    trained on ``make-flows --first-frame``) the first of ``frames`` and the most recent n - 1."""
    if first_frame:
        return [frames[0], *model_history(frames, n - 1)]
    return ([frames[0]] * max(n - len(frames), 0) + list(frames))[-n:]


def plan_from_files(model_dir: str | Path, image: str | Path, instruction: str, *, history: list | None = None,
                    points: str | Path | None = None, steps: int | None = None, num_samples: int = 1,
                    seed: int = 0, goal: list[float] | None = None, out: str | Path | None = None,
                    readout: list[str] | None = None, token_file: str | Path | None = None,
                    snap: bool = False) -> dict:
    """``model_dir``: a model folder, or the ``ws://`` URL of a ``roboflow4d serve`` (its token in
    ``token_file``). ``goal``: (x, y, z) metres, world frame, for a model that reads its goal from keypoints:
    where the gripper's points are to end around, in place of the goal it reads; ``snap``: the plans end
    exactly at that goal (:meth:`~roboflow4d.model.roboflow4d.RoboFlow4D.plan`)."""
    from roboflow4d.serve import is_planner_url

    if out:
        output_file(out)  # before any work: a folder or an unwritable place is refused now, not after planning
    remote = is_planner_url(str(model_dir))
    if remote and (goal is not None or readout or snap):
        raise RoboFlow4DError("--goal, --readout and --snap-goal change a model in this process; a served model "
                              "takes none of them (start it with `roboflow4d serve --snap-goal` to snap)")
    if goal is not None and len(goal) != 3:
        raise RoboFlow4DError(f"a goal is three numbers (x y z, metres, world frame), got {len(goal)}")
    if remote:
        from roboflow4d.serve.client import client_for

        refuse_empty(instruction)
        model, warning = client_for(str(model_dir), token_file), None
        spec = model.spec
    else:
        model = RoboFlow4D.from_pretrained(model_dir, readout=readout)
        warning = check_instruction(model, instruction)
        spec = ModelSpec.of(model, "local")
    frames = [load_image(p) for p in [*(history or []), image]]
    if len({f.shape for f in frames}) != 1:
        raise RoboFlow4DError("the history images and the current image must have the same size")
    h, w = frames[-1].shape[1:]
    if h != w:  # every training image is square (a ManiSkill or LIBERO camera); the encoders would squash it
        raise RoboFlow4DError(f"{image} is {w}x{h}: the model was trained on square camera images; crop it to "
                              "the camera's square view first")
    frames = model_history(frames, spec.history, spec.first_frame)
    uv = load_points(points, spec.num_points, (h, w)) if points else None
    start = time.perf_counter()
    if remote:
        request = PlanRequest(torch.stack(frames).permute(0, 2, 3, 1).numpy(), instruction,
                              None if uv is None else uv.numpy(), seed=seed, num_samples=num_samples, steps=steps)
        flow = torch.from_numpy(model.plan(request))
        model.close()
    else:
        flow = model.plan(torch.stack(frames)[None], [instruction], None if uv is None else uv[None], steps=steps,
                          num_samples=num_samples, generator=torch.Generator().manual_seed(seed),
                          goal=None if goal is None else torch.tensor([goal], dtype=torch.float32), snap=snap)[0]
    latency = time.perf_counter() - start
    result = {"flow": flow.tolist(), "shape": list(flow.shape), "units": "metres, world frame",
              "latency_s": latency, "instruction": instruction, "with_points": uv is not None,
              "steps": steps or (None if remote else model.config.diffusion.sample_steps), "goal": goal,
              "snap": snap,
              "planner": str(model_dir) if remote else None, "warnings": [warning] if warning else []}
    if out:
        write_json(out, result)
    return result
