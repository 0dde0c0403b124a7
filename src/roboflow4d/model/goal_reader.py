"""The goal read by its own head, trained where it is seen (``goal_reader``).

The goal of a sample is where its gripper's points end: their mean at the last keyframe. The camera is
fixed, so that point has a pixel in the frame the keypoint net reads, and training knows it. The reader
makes one map over the keypoint net's features of that frame (:class:`~roboflow4d.model.keypoints.
TableKeypoints`), modulated by the condition (which atomic task this is decides which object the goal is
near: the cube for a reach, the goal sphere for a carry; with ``goal_reader_maps``, several maps of the
frame alone that the condition only chooses among), and its softmax over the pixels is trained by
cross-entropy to the goal's pixel, spread bilinearly over the four nearest cells so that the expected pixel
of a perfect map is the goal's own (:func:`pixel_target`). A glimpse of the frame at the expected pixel then
reads the goal's height, and the goal is that pixel lifted along its ray to that height; the goal loss
(``diffusion.lambda_goal``) trains the height and, through the expected pixel, the map too. With
``diffusion.lambda_goal_height`` the height is trained by its own error instead: the goal's x and y, which
slide along the ray as the height changes, then train the map alone, so the height does not learn to make
up for a pixel that is off.

With ``goal_reader_offset`` the map and glimpse look for the goal minus that offset instead: where the
tool centre goes (on PickCube the cube or the goal sphere, things the camera sees, where the goal itself
sits some 7 cm above them in mid-air), and the goal is what they find plus the offset.

This replaces the pointer of ``goal_from_keypoints`` (:class:`~roboflow4d.model.keypoints.KeypointGoal`),
whose only signal is the goal's 3D error through a mixture of keypoints: a mixture can stand in for a goal
without any keypoint being at it. Here the map is told in the image where the goal is, one sample at a
time. The goal reaches the FlowDiT as the pointer's did: a memory token and a condition term.

Off in both presets: the paper reads no goal.
"""

from __future__ import annotations

import torch
from torch import nn

from roboflow4d.model.config import ModelConfig
from roboflow4d.model.encoders import point_crops
from roboflow4d.model.keypoints import (
    BANDS,
    COORD_BOUND,
    HEIGHT_SCALE,
    HIDDEN,
    GivenGoal,
    GoalReading,
    expected_pixel,
    lift_to_plane,
    shown_goal,
)
from roboflow4d.model.layers import fourier_features, mlp

DILATION = 4  # of the reader's own convolution: its map sees some 30 pixels of the frame around each cell


def pixel_target(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Pixels (B, 2) in image fractions -> (B, h w) a distribution over an h x w map's cells: the pixel
    spread bilinearly over the four cells whose centres ((i + 0.5) / w) surround it, so that its expected
    pixel (:func:`~roboflow4d.model.keypoints.expected_pixel`) is the pixel itself; a pixel beyond the outer
    cells' centres is moved onto them."""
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


def peak_pixel(weights: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, h, w) a map's weights summing to one -> (B, 2) the expected pixel (image fractions) of the weights
    within ``radius`` cells (in x and in y) of each map's most probable cell, renormalised there; radius 0:
    of the whole map (:func:`~roboflow4d.model.keypoints.expected_pixel`). The gradient reaches the
    weights in the window."""
    if radius <= 0:
        return expected_pixel(weights[:, None])[:, 0]
    b, h, w = weights.shape
    peak = weights.flatten(1).argmax(1)
    rows = torch.arange(h, device=weights.device)[None, :, None]
    cols = torch.arange(w, device=weights.device)[None, None, :]
    near = (((rows - (peak // w)[:, None, None]).abs() <= radius)
            & ((cols - (peak % w)[:, None, None]).abs() <= radius))
    window = weights * near
    return expected_pixel((window / window.flatten(1).sum(1)[:, None, None])[:, None])[:, 0]


def glimpse_inputs(frame: torch.Tensor, uv: torch.Tensor, side: int,
                   shift: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """What the reader's glimpse head reads: the ``side`` x ``side`` crops (B, P, 3 side^2) of ``frame``
    (B, 3, H, W) about the pixels ``uv`` (B, P, 2, image fractions) moved by ``shift`` (B, 2, or B, P, 2
    one per pixel; pixels of ``frame``) if given, and the unmoved pixels (B, P, 2) in [-1, 1]."""
    h, w = frame.shape[-2:]
    centre = uv * uv.new_tensor([w, h])
    if shift is not None:
        centre = centre + (shift[:, None] if shift.dim() == 2 else shift)
    return point_crops(frame, centre, side), uv * 2 - 1


class GoalReader(nn.Module):
    """The keypoint net's features of one frame (B, HIDDEN, h, w), that frame (B, 3, H, W) in [0, 1], its
    camera and the context (B, D) -> a :class:`~roboflow4d.model.keypoints.GoalReading` whose log-weights
    are the map's log-softmax over its cells, (B, h, w) (and no candidates)."""

    def __init__(self, config: ModelConfig, context_dim: int):
        super().__init__()
        c = config.dim
        self.plane_z = config.keypoint_plane_z
        self.side = config.keypoint_glimpse
        self.peak = config.goal_reader_peak
        self.spread = config.goal_reader_glimpse_spread
        self.fallback_peak = config.goal_reader_fallback_peak  # read by model/frame_choice.py
        self.conv = nn.Sequential(nn.Conv2d(HIDDEN, HIDDEN, 3, padding=DILATION, dilation=DILATION),
                                  nn.GroupNorm(4, HIDDEN), nn.GELU())
        maps = config.goal_reader_maps
        # the condition modulates one map (FiLM), or with goal_reader_maps chooses among maps of the frame
        # alone; zero either way: the same map for every condition at first
        self.film = None if maps else nn.Linear(context_dim, 2 * HIDDEN)
        self.choose = nn.Linear(context_dim, maps) if maps else None
        condition = self.choose if maps else self.film
        nn.init.zeros_(condition.weight)
        nn.init.zeros_(condition.bias)
        self.to_map = nn.Sequential(nn.GELU(), nn.Conv2d(HIDDEN, max(maps, 1), 1))
        self.height_context = config.goal_reader_height_context
        self.height_own_loss = config.diffusion.lambda_goal_height > 0
        self.height = mlp(3 * self.side ** 2 + 2 + (context_dim if self.height_context else 0), c, 1)
        nn.init.zeros_(self.height[-1].weight)  # the goal starts on the plane
        nn.init.zeros_(self.height[-1].bias)
        self.embed = mlp(3 * (1 + 2 * BANDS), c, c)
        # where the goal is from what the map and glimpse find (goal_reader_offset): part of the config, not
        # of the weights
        self.register_buffer("offset", torch.tensor(config.goal_reader_offset), persistent=False)
        # goal_reader_start_height: a glimpse head of its own for the start frame, made without drawing from
        # the global generator, so that every other weight of the model starts as it would without it
        self.start_height, self.start_side = None, config.goal_reader_start_glimpse or self.side
        if config.goal_reader_start_height:
            with torch.random.fork_rng(devices=[]):
                inputs = self.height[0].in_features - 3 * self.side ** 2 + 3 * self.start_side ** 2
                self.start_height = mlp(inputs, c, 1)
            nn.init.zeros_(self.start_height[-1].weight)
            nn.init.zeros_(self.start_height[-1].bias)

    def forward(self, features: torch.Tensor, frame: torch.Tensor, intrinsic: torch.Tensor,
                extrinsic: torch.Tensor, context: torch.Tensor, position_mean: torch.Tensor,
                position_std: torch.Tensor, given: torch.Tensor | GivenGoal | None = None,
                glimpse_at: torch.Tensor | None = None, glimpse_shift: torch.Tensor | None = None,
                start_frame: bool = False) -> GoalReading:
        """``features`` (B, HIDDEN, h, w) and ``frame`` (B, 3, H, W) of one frame, or (B, F, HIDDEN, h, w)
        and (B, F, 3, H, W) of F frames of one fixed camera (``goal_reader_frame="both"``): then one map
        spans all their cells, so it can find the goal in whichever frame shows it, and the height is the
        mean of each frame's glimpse's, weighted by the map's share in that frame.
        ``given`` (B, 3, normalised, or a :class:`~roboflow4d.model.keypoints.GivenGoal`): the goals the
        FlowDiT is given in place of the ones read (a row of NaN: the one read; see
        :func:`~roboflow4d.model.keypoints.shown_goal`); the reading itself is the reader's either way.
        The glimpse that reads the height is taken at ``glimpse_at`` (B, 2, image fractions;
        ``goal_reader_glimpse_at_goal``; None: the map's expected pixel), moved by ``glimpse_shift`` (B, 2,
        pixels of ``frame``; ``goal_reader_glimpse_jitter``; None: not moved); the goal is lifted from the
        expected pixel either way
        (with ``goal_reader_peak``, the expected pixel near the map's peak: :func:`peak_pixel`). In
        eval mode with ``goal_reader_glimpse_spread`` and no shift, the height is read from nine glimpses
        about that place (:meth:`spread_height`). The reading's log-weights are the map's over the pixels,
        (B, h, w), summed over the frames. ``start_frame``: the frame is the start frame, whose height
        the start frame's own glimpse head reads where there is one (``goal_reader_start_height``)."""
        if features.dim() == 4:
            features, frame = features[:, None], frame[:, None]
        b, f, _, h, w = features.shape
        joint = self.map_log_weights(features, context).view(b, f, h, w)
        log_weights = torch.logsumexp(joint, dim=1)  # over the pixels, whichever frame
        uv = peak_pixel(log_weights.exp(), self.peak)[:, None]  # (B, 1, 2), image fractions
        at = uv if glimpse_at is None else glimpse_at[:, None]
        height_context = context if self.height_context else None
        spread = self.spread and not self.training and glimpse_shift is None
        head = self.start_height if start_frame and self.start_height is not None else self.height
        heights = torch.stack([  # (B, F): each frame's glimpse's
            (self.spread_height(frame[:, i], at, height_context, head) if spread
             else self.glimpse_height(frame[:, i], at, height_context, glimpse_shift, head)).squeeze(-1)
            for i in range(f)], dim=-1)
        if f == 1:
            height = heights
        else:  # each frame's height, by the map's share in it
            height = (torch.logsumexp(joint.flatten(2), dim=-1).exp() * heights).sum(-1, keepdim=True)
        z = self.plane_z + HEIGHT_SCALE * height
        if self.height_own_loss:  # the same point; its x, y reach the map but not the height
            found = lift_to_plane(uv, intrinsic, extrinsic, z.detach())[:, 0]
            found = found + torch.nn.functional.pad(z - z.detach(), (2, 0))
        else:
            found = lift_to_plane(uv, intrinsic, extrinsic, z)[:, 0]
        point = found + self.offset
        goal = COORD_BOUND * torch.tanh((point - position_mean) / position_std / COORD_BOUND)
        embed = self.embed(fourier_features(shown_goal(goal, given) / COORD_BOUND, BANDS))
        return GoalReading(goal, embed, log_weights, None)

    def map_log_weights(self, features: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """(B, h w) the map's log-softmax over the cells of one frame's features (B, HIDDEN, h, w), or
        (B, F h w) over all the cells of F frames' (B, F, HIDDEN, h, w): of one map modulated by the
        context, or with ``goal_reader_maps`` of the mixture of the frames' maps, weighted by the context's
        choice."""
        if features.dim() == 4:
            features = features[:, None]
        b, f = features.shape[:2]
        hidden = self.conv(features.flatten(0, 1))  # (B F, HIDDEN, h, w)
        if self.choose is None:
            scale, shift = self.film(context)[:, :, None, None].repeat_interleave(f, 0).chunk(2, dim=1)
            logits = self.to_map(hidden * (1 + scale) + shift).view(b, -1)
            return torch.log_softmax(logits, dim=-1)
        maps = self.to_map(hidden)  # (B F, M, h, w)
        maps = maps.view(b, f, maps.shape[1], -1).transpose(1, 2).flatten(2)  # (B, M, F h w)
        maps = torch.log_softmax(maps, dim=-1)
        return torch.logsumexp(torch.log_softmax(self.choose(context), dim=-1)[:, :, None] + maps, dim=1)

    def spread_height(self, frame: torch.Tensor, uv: torch.Tensor, context: torch.Tensor | None,
                      head: nn.Module | None = None) -> torch.Tensor:
        """(B, 1) the mean of the heights :meth:`glimpse_height` reads (with ``head``) from nine glimpses of
        ``frame`` about ``uv`` (B, 1, 2): at it and ``goal_reader_glimpse_spread`` pixels from it in x, y or
        both."""
        steps = torch.tensor([-1.0, 0.0, 1.0], device=frame.device, dtype=frame.dtype) * self.spread
        shifts = torch.cartesian_prod(steps, steps)  # (9, 2)
        b, n = frame.shape[0], len(shifts)
        heights = self.glimpse_height(frame, uv.expand(b, n, 2), context, shifts.expand(b, n, 2), head)  # (B, 9)
        return heights.mean(1, keepdim=True)

    def glimpse_height(self, frame: torch.Tensor, uv: torch.Tensor, context: torch.Tensor | None = None,
                       shift: torch.Tensor | None = None, head: nn.Module | None = None) -> torch.Tensor:
        """The goal's height above the plane (B, 1, in units of HEIGHT_SCALE) read from the glimpse of
        ``frame`` at ``uv`` (B, 1, 2, image fractions; or B, P, 2: a height per pixel, B, P), moved by
        ``shift`` (B, 2 or B, P, 2, pixels) if given, and with ``goal_reader_height_context`` from the
        ``context`` (B, D) too, by ``head`` (None: the reader's own glimpse head; the start frame's head's
        glimpse is ``goal_reader_start_glimpse`` pixels wide); the glimpse follows the pixel but does not
        move it."""
        side = self.start_side if head is not None and head is self.start_height else self.side
        features = list(glimpse_inputs(frame, uv.detach(), side, shift))
        if context is not None:
            features.append(context[:, None].expand(-1, uv.shape[1], -1))
        return (self.height if head is None else head)(torch.cat(features, dim=-1)).squeeze(-1)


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
