"""The optional goal module's configuration: ``ModelConfig.goal`` (None: the paper's model, no goal).

A model with a goal finds keypoints in its start frame (:class:`~roboflow4d.model.goal.keypoints.
TableKeypoints`) and reads from them where the gripper's points end: by a pointer at the keypoints (the
StackCube recipe), or, with ``reader``, by a map trained on the goal's pixel and a glimpse that reads its
height (the PickCube recipe, :mod:`roboflow4d.model.goal.reader`). The goal it reads is a memory token and a
condition term of the FlowDiT. The recipes and their results are in docs/recipes.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from roboflow4d.errors import RoboFlow4DError


@dataclass(frozen=True)
class ReadoutConfig:
    """How a trained reader is read in planning (eval mode); it changes no weights, so a trained model may be
    read either way (``plan``, ``eval-flow`` and ``eval`` take ``--readout KEY=VALUE``)."""

    # > 0: the height is the mean of nine glimpses, at the pixel and this many pixels from it in x, in y or
    # both, so that a head trained on jittered glimpses is read about where it was trained; 0: one glimpse
    glimpse_spread: float = 0.0
    # > 0: the reader reads the start frame too, and where the oldest frame's map is flat (its largest cell's
    # probability below this) and the start frame's map is more peaked, the goal is the start frame's reading
    # (on PickCube the arm at rest hides the goal sphere in a third of first frames); needs ``start_head``
    fallback_peak: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.glimpse_spread) and self.glimpse_spread >= 0):
            raise RoboFlow4DError(f"readout glimpse_spread must be >= 0 (pixels), got {self.glimpse_spread}")
        if not 0 <= self.fallback_peak < 1:
            raise RoboFlow4DError(f"readout fallback_peak must be in [0, 1) (a probability), got {self.fallback_peak}")


@dataclass(frozen=True)
class ReaderConfig:
    """The goal read by its own head (see :mod:`roboflow4d.model.goal.reader`), from the oldest history frame
    (with flows made by ``make-flows --first-frame``, the episode's first)."""

    # where the gripper's points end relative to what the reader finds, metres, world frame (on PickCube the
    # tool centre's point above the cube or the goal sphere); the map and glimpse look for the goal minus it
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    maps: int = 2  # maps of the frame alone; the condition chooses among them (which atomic task this is)
    # training: the glimpse is taken at the goal's own pixel, moved uniformly by up to this many pixels
    glimpse_jitter: float = 2.0
    lambda_pixel: float = 0.1  # the map's cross-entropy to the goal's pixel
    lambda_height: float = 1.0  # the glimpse head's squared height error (units of 10 cm)
    # a second glimpse head for the start frame's reading (the fallback's), trained on the samples' start
    # frames and on goal views (train-flow --goal-views; --start-views: views of carry frames)
    start_head: bool = False
    readout: ReadoutConfig = field(default_factory=ReadoutConfig)

    def __post_init__(self) -> None:
        if len(self.offset) != 3 or not all(math.isfinite(x) for x in self.offset):
            raise RoboFlow4DError(f"goal reader offset must be three finite numbers (metres), got {self.offset!r}")
        if self.maps < 1:
            raise RoboFlow4DError(f"goal reader maps must be >= 1, got {self.maps}")
        if not (math.isfinite(self.glimpse_jitter) and self.glimpse_jitter >= 0):
            raise RoboFlow4DError(f"goal reader glimpse_jitter must be >= 0 (pixels), got {self.glimpse_jitter}")
        if self.lambda_pixel < 0 or self.lambda_height <= 0:
            raise RoboFlow4DError(f"goal reader lambda_pixel must be >= 0 and lambda_height > 0, got "
                                  f"{self.lambda_pixel} and {self.lambda_height}")
        if self.readout.fallback_peak and not self.start_head:
            raise RoboFlow4DError("readout fallback_peak reads the start frame with its own glimpse head: it needs "
                                  "a reader trained with goal.reader.start_head=true")


@dataclass(frozen=True)
class GoalConfig:
    """Keypoints of the start frame and the goal read from them (see the module docstring)."""

    keypoints: int = 8  # spatial soft-argmax keypoints, lifted along their rays to the plane z = plane_z
    plane_z: float = 0.02  # metres, world frame
    image_size: int = 0  # side in pixels of the frame the keypoint net sees; 0: the model's image_size
    keypoint_heights: bool = False  # each keypoint also reads its height above the plane from the image
    glimpse: int = 0  # side in pixels of each keypoint's glimpse, from which an MLP reads its height; 0: none
    lambda_goal: float = 0.5  # the read goal's squared error (normalised units)
    # the share of training samples whose FlowDiT is given the true goal in place of the goal read
    teacher_forcing: float = 0.0
    # > 0: each given goal moves toward the goal read by a share of the reading's error, uniform in [0, this]
    teacher_error: float = 0.0
    reader: ReaderConfig | None = None  # None: a pointer at the keypoints reads the goal

    def __post_init__(self) -> None:
        if self.keypoints < 1 or self.image_size < 0 or self.glimpse < 0:
            raise RoboFlow4DError(f"goal keypoints must be >= 1, image_size and glimpse >= 0, got {self.keypoints}, "
                                  f"{self.image_size}, {self.glimpse}")
        if self.lambda_goal <= 0:
            raise RoboFlow4DError(f"goal lambda_goal must be > 0 (it trains the goal read), got {self.lambda_goal}")
        if not 0.0 <= self.teacher_forcing <= 1.0:
            raise RoboFlow4DError(f"goal teacher_forcing must be in [0, 1], got {self.teacher_forcing}")
        if self.teacher_error < 0 or (self.teacher_error and not self.teacher_forcing):
            raise RoboFlow4DError(f"goal teacher_error must be >= 0 and moves the goals teacher_forcing gives: got "
                                  f"teacher_error={self.teacher_error}, teacher_forcing={self.teacher_forcing}")
        if self.reader is not None and not self.glimpse:
            raise RoboFlow4DError("the goal reader reads the goal's height from a glimpse: set goal.glimpse > 0")
