"""The goal read by its own head, trained where it is seen (``goal.reader``).

The goal of a sample is where its gripper's points end: their mean at the last keyframe. The camera is
fixed, so that point has a pixel in the frame the reader reads (the oldest history frame: with flows made
by ``make-flows --first-frame``, the episode's first, before the arm hides anything), and training knows
it. The reader makes ``maps`` maps over the keypoint net's features of that frame, among which the
condition chooses (which atomic task this is decides which object the goal is near: the cube for a reach,
the goal sphere for a carry). The chosen map's softmax over the cells is trained by cross-entropy to the
goal's pixel, spread bilinearly over the four nearest cells so that the expected pixel of a perfect map is
the goal's own (:func:`pixel_target`). A glimpse of the frame there reads the goal's height, trained by
its own squared error; the goal is the expected pixel lifted along its ray to that height. In training the
glimpse is taken at the goal's own pixel, moved by up to ``glimpse_jitter`` pixels, so that the head learns
heights from glimpses of the goal and not from a map that is still learning.

``offset``: the map and glimpse look for the goal minus it (on PickCube the tool centre's point, over
things the camera sees), and the goal is what they find plus it.

With ``start_head`` a second glimpse head reads the height of the start frame, for the fallback of
planning (``readout.fallback_peak``, :func:`read_oldest_or_start`): where the oldest frame's map is flat
(PickCube's arm at rest hides the goal sphere in a third of first frames), the same map reads the start
frame, and its reading is the goal. Off in both presets: the paper reads no goal.
"""

from __future__ import annotations

import torch
from torch import nn

from roboflow4d.model.encoders import point_crops
from roboflow4d.model.goal.config import GoalConfig
from roboflow4d.model.goal.keypoints import (
    BANDS,
    COORD_BOUND,
    HEIGHT_SCALE,
    HIDDEN,
    GivenGoal,
    GoalReading,
    expected_pixel,
    goal_embedding,
    lift_to_plane,
)
from roboflow4d.model.layers import mlp

DILATION = 4  # of the reader's own convolution: its map sees some 30 pixels of the frame around each cell


def pixel_target(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Pixels (B, 2) in image fractions -> (B, h w) a distribution over an h x w map's cells: the pixel
    spread bilinearly over the four cells whose centres ((i + 0.5) / w) surround it, so that its expected
    pixel (:func:`~roboflow4d.model.goal.keypoints.expected_pixel`) is the pixel itself; a pixel beyond the
    outer cells' centres is moved onto them."""
    b = uv.shape[0]
    x = (uv[:, 0] * w - 0.5).clamp(0, w - 1)
    y = (uv[:, 1] * h - 0.5).clamp(0, h - 1)
    x0, y0 = x.floor().clamp(max=w - 2).long(), y.floor().clamp(max=h - 2).long()
    fx, fy = x - x0, y - y0
    target = uv.new_zeros(b, h * w)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            target.scatter_add_(1, ((y0 + dy) * w + x0 + dx)[:, None], (wy * wx)[:, None])
    return target


def glimpse_inputs(frame: torch.Tensor, uv: torch.Tensor, side: int,
                   shift: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """What a glimpse head reads: the ``side`` x ``side`` crops (B, P, 3 side^2) of ``frame`` (B, 3, H, W)
    about the pixels ``uv`` (B, P, 2, image fractions) moved by ``shift`` (B, 2, or B, P, 2 one per pixel;
    pixels of ``frame``) if given, and the unmoved pixels (B, P, 2) in [-1, 1]."""
    h, w = frame.shape[-2:]
    centre = uv * uv.new_tensor([w, h])
    if shift is not None:
        centre = centre + (shift[:, None] if shift.dim() == 2 else shift)
    return point_crops(frame, centre, side), uv * 2 - 1


class GoalReader(nn.Module):
    """The keypoint net's features of one frame (B, HIDDEN, h, w), that frame (B, 3, H, W) in [0, 1], its
    camera and the context (B, D) -> a :class:`~roboflow4d.model.goal.keypoints.GoalReading` whose
    log-weights are the map's log-softmax over its cells, (B, h, w)."""

    def __init__(self, goal: GoalConfig, dim: int, context_dim: int):
        super().__init__()
        reader, c = goal.reader, dim
        self.plane_z = goal.plane_z
        self.side = goal.glimpse
        self.readout = reader.readout
        self.conv = nn.Sequential(nn.Conv2d(HIDDEN, HIDDEN, 3, padding=DILATION, dilation=DILATION),
                                  nn.GroupNorm(4, HIDDEN), nn.GELU())
        self.choose = nn.Linear(context_dim, reader.maps)  # zero: the same mixture for every condition at first
        nn.init.zeros_(self.choose.weight)
        nn.init.zeros_(self.choose.bias)
        self.to_map = nn.Sequential(nn.GELU(), nn.Conv2d(HIDDEN, reader.maps, 1))
        self.height = mlp(3 * self.side ** 2 + 2, c, 1)
        nn.init.zeros_(self.height[-1].weight)  # the goal starts on the plane
        nn.init.zeros_(self.height[-1].bias)
        self.embed = mlp(3 * (1 + 2 * BANDS), c, c)
        self.register_buffer("offset", torch.tensor(reader.offset), persistent=False)  # config, not weights
        # start_head: made without drawing from the global generator, so that every other weight of the
        # model starts as it would without it
        self.start_height = None
        if reader.start_head:
            with torch.random.fork_rng(devices=[]):
                self.start_height = mlp(3 * self.side ** 2 + 2, c, 1)
            nn.init.zeros_(self.start_height[-1].weight)
            nn.init.zeros_(self.start_height[-1].bias)

    def forward(self, features: torch.Tensor, frame: torch.Tensor, intrinsic: torch.Tensor,
                extrinsic: torch.Tensor, context: torch.Tensor, position_mean: torch.Tensor,
                position_std: torch.Tensor, given: torch.Tensor | GivenGoal | None = None,
                glimpse_at: torch.Tensor | None = None, glimpse_shift: torch.Tensor | None = None,
                start_frame: bool = False) -> GoalReading:
        """``given``: goals the FlowDiT is given in place of the ones read (see
        :func:`~roboflow4d.model.goal.keypoints.shown_goal`). The glimpse that reads the height is taken at
        ``glimpse_at`` (B, 2, image fractions; training: the goal's pixel; None: the map's expected pixel),
        moved by ``glimpse_shift`` (B, 2, pixels of ``frame``); in eval mode with ``readout.glimpse_spread``
        and no shift, from nine glimpses about it (:meth:`spread_height`). The goal is lifted from the
        expected pixel either way. ``start_frame``: the frame is the start frame, whose height the start
        head reads where there is one."""
        b, _, h, w = features.shape
        log_weights = self.map_log_weights(features, context).view(b, h, w)
        uv = expected_pixel(log_weights.exp()[:, None])  # (B, 1, 2), image fractions
        at = uv if glimpse_at is None else glimpse_at[:, None]
        head = self.start_height if start_frame and self.start_height is not None else self.height
        if self.readout.glimpse_spread and not self.training and glimpse_shift is None:
            height = self.spread_height(frame, at, head)
        else:
            height = self.glimpse_height(frame, at, glimpse_shift, head)
        z = self.plane_z + HEIGHT_SCALE * height
        # the same point; its x, y reach the map but not the height, which its own loss trains
        found = lift_to_plane(uv, intrinsic, extrinsic, z.detach())[:, 0]
        found = found + torch.nn.functional.pad(z - z.detach(), (2, 0))
        point = found + self.offset
        goal = COORD_BOUND * torch.tanh((point - position_mean) / position_std / COORD_BOUND)
        return GoalReading(goal, goal_embedding(self.embed, goal, given), log_weights)

    def map_log_weights(self, features: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """(B, h w) the log-softmax over the cells of one frame's features (B, HIDDEN, h, w): the mixture of
        the frame's maps, weighted by the context's choice."""
        b = features.shape[0]
        maps = self.to_map(self.conv(features))  # (B, M, h, w)
        maps = torch.log_softmax(maps.view(b, maps.shape[1], -1), dim=-1)
        return torch.logsumexp(torch.log_softmax(self.choose(context), dim=-1)[:, :, None] + maps, dim=1)

    def spread_height(self, frame: torch.Tensor, uv: torch.Tensor, head: nn.Module) -> torch.Tensor:
        """(B, 1) the mean of the heights read by ``head`` from nine glimpses of ``frame`` about ``uv``
        (B, 1, 2): at it and ``readout.glimpse_spread`` pixels from it in x, y or both."""
        steps = torch.tensor([-1.0, 0.0, 1.0], device=frame.device, dtype=frame.dtype) * self.readout.glimpse_spread
        shifts = torch.cartesian_prod(steps, steps)  # (9, 2)
        b, n = frame.shape[0], len(shifts)
        heights = self.glimpse_height(frame, uv.expand(b, n, 2), shifts.expand(b, n, 2), head)  # (B, 9)
        return heights.mean(1, keepdim=True)

    def glimpse_height(self, frame: torch.Tensor, uv: torch.Tensor, shift: torch.Tensor | None = None,
                       head: nn.Module | None = None) -> torch.Tensor:
        """The goal's height above the plane (B, P, in units of HEIGHT_SCALE) read by ``head`` (None: the
        reader's own glimpse head) from the glimpses of ``frame`` at ``uv`` (B, P, 2, image fractions),
        moved by ``shift`` (B, 2 or B, P, 2, pixels) if given; the glimpse follows the pixel but does not
        move it."""
        crops, where = glimpse_inputs(frame, uv.detach(), self.side, shift)
        return (self.height if head is None else head)(torch.cat([crops, where], dim=-1)).squeeze(-1)


def read_oldest_or_start(reader: GoalReader, features: torch.Tensor, frame: torch.Tensor, *rest) -> GoalReading:
    """The reader of the oldest frame falling back on the start frame (``readout.fallback_peak``): the
    keypoint net's features of the start frame and the oldest (B, 2, HIDDEN, h, w, in that order), those
    frames (B, 2, 3, H, W) and the rest of :meth:`GoalReader.forward`'s arguments -> a reading whose goal and
    embedding are the start frame's where :func:`falls_back` says so and the oldest frame's elsewhere; its
    log-weights are both maps (B, 2, h, w) and its candidates both goals (B, 2, 3), the oldest frame's
    first. The same map reads both frames; the start head reads the start frame's height."""
    old = reader(features[:, 1], frame[:, 1], *rest)
    new = reader(features[:, 0], frame[:, 0], *rest, start_frame=True)
    log_weights = torch.stack([old.log_weights, new.log_weights], 1)
    use_start = falls_back(log_weights, reader.readout.fallback_peak)[:, None]
    return GoalReading(torch.where(use_start, new.goal, old.goal), torch.where(use_start, new.embed, old.embed),
                       log_weights, torch.stack([old.goal, new.goal], 1))


def falls_back(log_weights: torch.Tensor, threshold: float) -> torch.Tensor:
    """(B,) True where the start frame's reading replaces the oldest frame's: the oldest frame's map
    (``log_weights[:, 0]``, of both maps' (B, 2, h, w)) is flat, its largest cell's probability below
    ``threshold``, and the start frame's is more peaked."""
    peak = log_weights.flatten(2).max(-1).values.exp()  # (B, 2)
    return (peak[:, 0] < threshold) & (peak[:, 1] > peak[:, 0])


def pixel_loss(log_weights: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """(B,) the cross-entropy of a map's log-softmax over its cells (B, h, w) to the pixels ``uv`` (B, 2,
    image fractions), each spread over the cells by :func:`pixel_target`."""
    b, h, w = log_weights.shape
    return -(pixel_target(uv, h, w) * log_weights.view(b, -1)).sum(-1)


def height_loss(goal: torch.Tensor, target: torch.Tensor, position_std: torch.Tensor) -> torch.Tensor:
    """(B,) the squared error of read goals' heights, in units of HEIGHT_SCALE: goals and targets (B, 3)
    normalised by ``position_std`` (3,). The read goal's height is its glimpse's (plus the offset), whatever
    its pixel: a point lifted along its ray to a plane is on that plane."""
    return ((goal[:, 2] - target[:, 2]) * position_std[2] / HEIGHT_SCALE).square()
