"""One plan request, the same whether the model runs in this process or behind ``roboflow4d serve``.

A :class:`PlanRequest` holds what the model reads: its frames (oldest first, the current one last, chosen by
:func:`~roboflow4d.model.planning.model_history`), the instruction, the 2D query points on the current frame,
the start frame's camera where the model uses one, and the seed of the sampling noise. :class:`ModelSpec` is
what a caller must know of a model to build one, and what the service reports on its health endpoint.
:func:`check_request` refuses a request the model cannot read, with the fix in the message;
:func:`run_request` answers one. A seed per request (rather than a generator carried from call to call)
makes a remote plan equal to the in-process plan of the same request.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from roboflow4d.errors import RoboFlow4DError

MAX_IMAGE_SIDE = 1024  # pixels: a request frame may be larger than the model reads (it resizes), not huge
MAX_INSTRUCTION_CHARS = 1000
MAX_SAMPLES = 64


class RequestError(RoboFlow4DError):
    """A request refused, with an HTTP-like status: 400 bad request, 401 no or wrong token, 413 too large."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What a planner's caller needs of its model, and what names it in records."""

    model_id: str  # the first 16 hex digits of the weights' SHA-256
    history: int
    first_frame: bool  # the oldest frame read is the episode's first (make-flows --first-frame)
    num_points: int
    num_keyframes: int
    uses_camera: bool
    image_size: int  # the side the model resizes frames to
    trained_on: dict | None = None

    @classmethod
    def of(cls, model, model_id: str) -> ModelSpec:
        c = model.config
        return cls(model_id, c.history, c.history_first_frame, c.num_points, c.num_keyframes, c.uses_camera,
                   c.image_size, getattr(model, "trained_on", None))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelSpec:
        names = {f.name for f in dataclasses.fields(cls)}
        missing = names - set(data) - {"trained_on"}
        if missing:
            raise RoboFlow4DError(f"a planner's description lacks {', '.join(sorted(missing))}: is it a roboflow4d "
                                  "serve of this version?")
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclasses.dataclass
class PlanRequest:
    images: np.ndarray  # (T, H, W, 3) uint8, or float32 in [0, 1]; oldest first, square frames
    instruction: str
    query_points: np.ndarray | None = None  # (N, 2) float32 pixel [u, v] on the current frame; None: no points
    seed: int = 0
    num_samples: int = 1
    steps: int | None = None  # sampling steps; None: the model's own
    intrinsic: np.ndarray | None = None  # (3, 3) pixels, of the current frame (a model that uses its camera)
    extrinsic: np.ndarray | None = None  # (3, 4) or (4, 4) world -> camera


def _refuse(message: str, status: int = 400):
    raise RequestError(message, status)


def check_request(request: PlanRequest, spec: ModelSpec) -> None:
    """Refuse a request the model cannot read (a :class:`RequestError` naming the fix)."""
    images = request.images
    if images.ndim != 4 or images.shape[-1] != 3:
        _refuse(f"images must be (T, H, W, 3) RGB frames, got shape {tuple(images.shape)}")
    t, h, w, _ = images.shape
    if t != spec.history:
        _refuse(f"the model reads {spec.history} frames (oldest first, the current last), the request has {t}")
    if h != w:
        _refuse(f"frames are {w}x{h}: the model was trained on square camera images; crop to the square view")
    if not 8 <= h <= MAX_IMAGE_SIDE:
        _refuse(f"frames are {w}x{h}: give frames of 8 to {MAX_IMAGE_SIDE} pixels a side (the model reads "
                f"{spec.image_size})")
    if images.dtype == np.float32:
        if not np.isfinite(images).all():
            _refuse("images hold NaN or infinite values: send uint8 frames, or float32 in [0, 1]")
        if images.min() < 0 or images.max() > 1:
            _refuse("float32 images must lie in [0, 1]: divide uint8 frames by 255, or send them as uint8")
    elif images.dtype != np.uint8:
        _refuse(f"images must be uint8 (or float32 in [0, 1]), got {images.dtype}")
    if not isinstance(request.instruction, str) or not request.instruction.strip():
        _refuse("the instruction is empty: give the task in words, e.g. 'pick up the red cube'")
    if len(request.instruction) > MAX_INSTRUCTION_CHARS:
        _refuse(f"the instruction has {len(request.instruction)} characters; at most {MAX_INSTRUCTION_CHARS}")
    points = request.query_points
    if points is not None:
        if points.ndim != 2 or points.shape[1] != 2 or points.dtype != np.float32:
            _refuse(f"query points must be float32 (N, 2) pixel [u, v], got {points.dtype} {tuple(points.shape)}")
        if len(points) != spec.num_points:
            _refuse(f"the model plans for {spec.num_points} query points, the request has {len(points)}")
        if not np.isfinite(points).all():
            _refuse("query points hold NaN or infinite values")
        if ((points < 0) | (points >= np.array([w, h]))).any():
            _refuse(f"query points must lie on the {w}x{h} frame: 0 <= u < {w}, 0 <= v < {h}")
    if not 1 <= request.num_samples <= MAX_SAMPLES:
        _refuse(f"samples must be 1 to {MAX_SAMPLES}, got {request.num_samples}")
    if request.steps is not None and not 1 <= request.steps <= 1000:
        _refuse(f"steps must be 1 to 1000 (or left out for the model's own), got {request.steps}")
    if not 0 <= request.seed < 2**63:
        _refuse(f"the seed must be a non-negative 64-bit integer, got {request.seed}")
    for name, shapes in (("intrinsic", [(3, 3)]), ("extrinsic", [(3, 4), (4, 4)])):
        value = getattr(request, name)
        if value is not None and (value.shape not in shapes or not np.isfinite(value).all()):
            _refuse(f"the {name} must be a finite {' or '.join('x'.join(map(str, s)) for s in shapes)} matrix, got "
                    f"{tuple(value.shape)}")
    if spec.uses_camera and (request.intrinsic is None) != (request.extrinsic is None):
        _refuse("give both the intrinsic and the extrinsic of the current frame, or neither")


def instruction_warning(model, instruction: str) -> str | None:
    """A warning (None: none) when ``instruction`` is longer than the model reads, unless the model was trained
    on that very instruction (it learned from the same cut)."""
    kept = model.observation.readable_instruction(instruction)
    trained = (getattr(model, "trained_on", None) or {}).get("instructions") or []
    if kept != instruction and instruction not in trained:
        return (f"warning: the model reads at most {model.config.text_max_length} tokens of an instruction; of "
                f"{instruction!r} it reads {kept!r} (a model trained with --set text_max_length=N reads more)")
    return None


def report_cut_instruction(model, instruction: str) -> None:
    """Print :func:`instruction_warning` to stderr, once per model and instruction (an episode, or a client,
    repeats one instruction plan after plan)."""
    if not hasattr(model, "observation"):  # a stand-in for the model (a test's) reads no text
        return
    reported = model.__dict__.setdefault("_reported_instructions", set())
    if instruction not in reported:
        reported.add(instruction)
        warning = instruction_warning(model, instruction)
        if warning:
            import sys

            print(warning, file=sys.stderr)


def run_request(model, request: PlanRequest, goal: np.ndarray | None = None, snap: bool = False) -> np.ndarray:
    """The model's plans (S, N, K, 3), metres, world frame, for a request :func:`check_request` accepted;
    ``goal`` (3,), metres, world frame: given to a goal model in place of its own reading (the ladder's
    rung of a perfect reading, :mod:`roboflow4d.loop.ladder`); ``snap``: each plan bent to end at the goal
    (:meth:`~roboflow4d.model.roboflow4d.RoboFlow4D.plan`). Neither is part of the service's protocol."""
    report_cut_instruction(model, request.instruction)
    images = torch.from_numpy(np.ascontiguousarray(request.images)).permute(0, 3, 1, 2)
    images = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    uv = None if request.query_points is None else torch.from_numpy(np.asarray(request.query_points))[None]
    camera = None
    if model.config.uses_camera and request.intrinsic is not None:
        camera = (torch.from_numpy(np.asarray(request.intrinsic, np.float32))[None],
                  torch.from_numpy(np.asarray(request.extrinsic, np.float32)[:3])[None])
    plans = model.plan(images[None], [request.instruction], uv, num_samples=request.num_samples,
                       steps=request.steps, generator=torch.Generator().manual_seed(request.seed), camera=camera,
                       goal=None if goal is None else torch.as_tensor(goal, dtype=torch.float32).reshape(1, 3),
                       snap=snap)
    return plans[0].numpy()


class LocalPlanner:
    """A model in this process, answering plan requests as the service would."""

    def __init__(self, model, model_id: str = "local"):
        self.model = model
        self.spec = ModelSpec.of(model, model_id)

    def plan(self, request: PlanRequest, goal: np.ndarray | None = None, snap: bool = False) -> np.ndarray:
        """``goal``, ``snap``: see :func:`run_request` (only a model in this process takes them)."""
        check_request(request, self.spec)
        return run_request(self.model, request, goal, snap)
