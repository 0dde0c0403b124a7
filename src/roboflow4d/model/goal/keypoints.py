"""Table keypoints, and the goal read from them by a pointer.

A small convolutional net turns the start frame into K heatmaps; a softmax over each heatmap's pixels and
the expected pixel under it (the spatial soft-argmax of deep spatial autoencoders, Levine et al. 2016)
give K image points. Each is lifted along its camera ray to the horizontal plane ``z = plane_z`` (by
default the height of a 4 cm cube's centre on a table at z = 0), which turns "where in the image" into
"where on the table" exactly, with the camera, instead of leaving the network to learn that map.

The keypoints become K tokens of the FlowDiT's cross-attention memory (each carries its 3D point, its
pixel and which keypoint it is) and, flattened, a term of the condition. Nothing tells a heatmap which
object to follow: it learns that from the losses, end to end.

With ``keypoint_heights`` each keypoint also reads its height above that plane from the image (a second
map per keypoint, averaged under the same softmax); with ``glimpse`` its height is (also) read from the
pixels of the frame in a square centred on it, through an MLP that also knows where in the image the
keypoint is. From one view a pixel alone leaves the height open; the apparent size of a thing is what
tells it.

The pointer (:class:`KeypointGoal`) reads the goal from the keypoints directly: a softmax over them from
the condition (which atomic task this is, where the gripper is) and an offset; the goal loss pulls the
keypoint it points at toward each sample's goal, a much more direct signal for a heatmap than the flow loss
through the FlowDiT.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from roboflow4d.model.encoders import point_crops
from roboflow4d.model.goal.config import GoalConfig
from roboflow4d.model.layers import fourier_features, mlp

BANDS = 3  # Fourier bands of the keypoints' coordinates: few, so their gradients stay smooth
HIDDEN = 32  # channels of the heatmap net
COORD_BOUND = 3.0  # the keypoints' normalised coordinates are bounded softly to +-this
MIN_RAY_DEPTH, MAX_RAY_DEPTH = 0.05, 5.0  # metres along the optical axis: rays that never meet the plane
HEIGHT_SCALE = 0.1  # metres per unit of a keypoint's height map


def heatmap_weights(heatmaps: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """(B, K, h, w) heatmaps -> the softmax over each heatmap's pixels divided by ``temperature`` (K,)."""
    b, k, h, w = heatmaps.shape
    return torch.softmax(heatmaps.flatten(2) / temperature[:, None], dim=-1).view(b, k, h, w)


def expected_pixel(weights: torch.Tensor) -> torch.Tensor:
    """(B, K, h, w) pixel weights summing to one -> (B, K, 2) expected pixel (u, v) as fractions of the
    width and height; pixel centres sit at (i + 0.5) / w."""
    h, w = weights.shape[-2:]
    us = (torch.arange(w, device=weights.device, dtype=weights.dtype) + 0.5) / w
    vs = (torch.arange(h, device=weights.device, dtype=weights.dtype) + 0.5) / h
    return torch.stack([(weights.sum(2) * us).sum(-1), (weights.sum(3) * vs).sum(-1)], dim=-1)


def lift_to_plane(uv: torch.Tensor, intrinsic: torch.Tensor, extrinsic: torch.Tensor,
                  plane_z: float | torch.Tensor) -> torch.Tensor:
    """Image points (B, K, 2) in fractions of the image -> the world points (B, K, 3) where their camera
    rays meet the plane z = ``plane_z`` (a number, or one height per point, (B, K)). ``intrinsic``
    (B, 3, 3) normalised (see model/flow_space.py), ``extrinsic`` (B, 3, 4) world -> camera. A ray that
    meets the plane behind the camera or very far (one looking at or above the horizon) stops at the
    nearest end of [MIN_RAY_DEPTH, MAX_RAY_DEPTH]."""
    rays = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    rays = torch.einsum("bij,bkj->bki", torch.linalg.inv(intrinsic), rays)  # camera frame, unit depth
    rotation, translation = extrinsic[:, :, :3], extrinsic[:, :, 3]
    direction = torch.einsum("bji,bkj->bki", rotation, rays)  # world frame, per unit of depth
    origin = -torch.einsum("bji,bj->bi", rotation, translation)[:, None]
    dz = direction[..., 2]
    safe = torch.where(dz.abs() < 1e-6, torch.full_like(dz, -1e-6), dz)
    depth = ((plane_z - origin[..., 2]) / safe).clamp(MIN_RAY_DEPTH, MAX_RAY_DEPTH)
    return origin + depth[..., None] * direction


class Keypoints(NamedTuple):
    tokens: torch.Tensor  # (B, K, C) memory tokens
    condition: torch.Tensor  # (B, C) a term of T_3D
    position: torch.Tensor  # (B, K, 3) world points, normalised like the flows and softly bounded
    points: torch.Tensor  # (B, K, 3) world points, metres
    uv: torch.Tensor  # (B, K, 2) pixels, image fractions
    features: torch.Tensor  # (B, HIDDEN, h, w) the heatmap net's features, before its last layer


class TableKeypoints(nn.Module):
    """The start frame (B, 1, 3, H, W) in [0, 1] and its camera -> :class:`Keypoints` of K keypoints."""

    def __init__(self, goal: GoalConfig, dim: int):
        super().__init__()
        k, c = goal.keypoints, dim
        self.plane_z = goal.plane_z
        self.heights = goal.keypoint_heights
        self.net = nn.Sequential(
            nn.Conv2d(3, HIDDEN, 5, stride=2, padding=2), nn.GroupNorm(4, HIDDEN), nn.GELU(),
            nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1), nn.GroupNorm(4, HIDDEN), nn.GELU(),
            nn.Conv2d(HIDDEN, 2 * k if self.heights else k, 3, padding=1),
        )
        if self.heights:  # every keypoint starts on the plane
            nn.init.zeros_(self.net[-1].weight[k:])
            nn.init.zeros_(self.net[-1].bias[k:])
        self.glimpse_side = goal.glimpse
        if self.glimpse_side:  # every keypoint starts on the plane
            self.glimpse = mlp(3 * self.glimpse_side ** 2 + 2, c, 1)
            nn.init.zeros_(self.glimpse[-1].weight)
            nn.init.zeros_(self.glimpse[-1].bias)
        self.log_temperature = nn.Parameter(torch.zeros(k))
        self.identity = nn.Parameter(torch.randn(k, c) * 0.02)
        self.embed = mlp(5 * (1 + 2 * BANDS), c, c)
        self.to_condition = mlp(5 * k, c, c)

    def forward(self, frames: torch.Tensor, intrinsic: torch.Tensor, extrinsic: torch.Tensor,
                position_mean: torch.Tensor, position_std: torch.Tensor) -> Keypoints:
        b = frames.shape[0]
        frame = frames.flatten(0, 1)  # (B, 3, H, W)
        features = self.trunk(frame)
        maps = self.net[-1](features)
        k = self.log_temperature.shape[0]
        weights = heatmap_weights(maps[:, :k], self.log_temperature.exp())
        uv = expected_pixel(weights)
        plane_z = torch.full_like(uv[..., 0], self.plane_z)  # (B, K), metres
        if self.heights:
            plane_z = plane_z + HEIGHT_SCALE * (weights * maps[:, k:]).sum((-2, -1))
        if self.glimpse_side:
            plane_z = plane_z + HEIGHT_SCALE * self.glimpse_height(frame, uv)
        uv, plane_z = uv.reshape(b, -1, 2), plane_z.reshape(b, -1)
        points = lift_to_plane(uv, intrinsic, extrinsic, plane_z)
        # normalised like the flows and softly bounded: a keypoint near the horizon lifts metres away
        position = COORD_BOUND * torch.tanh((points - position_mean) / position_std / COORD_BOUND)
        coords = torch.cat([position, uv * 2 - 1], dim=-1)  # (B, K, 5)
        tokens = self.embed(fourier_features(coords, BANDS)) + self.identity
        return Keypoints(tokens, self.to_condition(coords.flatten(1)), position, points, uv, features)

    def trunk(self, frame: torch.Tensor) -> torch.Tensor:
        """Frames (B, 3, H, W) in [0, 1] -> the heatmap net's features (B, HIDDEN, h, w), before its last layer."""
        return self.net[:-1]((frame - 0.5) / 0.25)

    def glimpse_height(self, frame: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Each keypoint's height (B, K, in units of HEIGHT_SCALE) read from its glimpse of ``frame``
        (B, 3, H, W) at ``uv`` (B, K, 2, image fractions). The glimpse follows the keypoint but does not move
        it: the height's gradient stops at the pixel."""
        h, w = frame.shape[-2:]
        centre = uv.detach() * torch.tensor([w, h], dtype=uv.dtype, device=uv.device)
        pixels = point_crops(frame, centre, self.glimpse_side)  # (B, K, 3 S^2)
        return self.glimpse(torch.cat([pixels, uv.detach() * 2 - 1], dim=-1)).squeeze(-1)


class GoalReading(NamedTuple):
    goal: torch.Tensor  # (B, 3) normalised: the goal read
    embed: torch.Tensor  # (B, C) for the FlowDiT's memory and condition: of the goal, or of the one given
    log_weights: torch.Tensor  # (B, K) the pointer's log-softmax over the keypoints; a reader: its map's (B, h, w)
    candidates: torch.Tensor | None = None  # a reader that falls back: both frames' goals (B, 2, 3)


class GivenGoal(NamedTuple):
    """Goals given to the FlowDiT in training (``teacher_error``): the true goals (B, 3, normalised; a row of
    NaN: the one read) moved toward the goals read by ``error_scale`` (B,) times the reading's own error."""
    goal: torch.Tensor
    error_scale: torch.Tensor


def shown_goal(read: torch.Tensor, given: torch.Tensor | GivenGoal | None) -> torch.Tensor:
    """The goal the FlowDiT is shown (B, 3, normalised): the one ``read``, or where ``given`` has a row (not
    NaN) that one; a :class:`GivenGoal` row is its goal plus its scale times the reading's error, read minus
    goal, with no gradient into the reading (0: the goal given, 1: the goal read)."""
    if given is None:
        return read
    if isinstance(given, GivenGoal):
        given = given.goal + given.error_scale[:, None] * (read.detach() - given.goal)
    return torch.where(given.isnan(), read, given)


def goal_embedding(embed: nn.Module, goal: torch.Tensor, given: torch.Tensor | GivenGoal | None) -> torch.Tensor:
    """(B, C) the FlowDiT's embedding of the goal it is shown (:func:`shown_goal`)."""
    return embed(fourier_features(shown_goal(goal, given) / COORD_BOUND, BANDS))


class KeypointGoal(nn.Module):
    """The goal read from the keypoints: context (B, D) and keypoint positions (B, K, 3, normalised) -> a
    :class:`GoalReading`: a softmax-weighted keypoint plus an offset, both from the context."""

    def __init__(self, goal: GoalConfig, dim: int, context_dim: int):
        super().__init__()
        self.pointer = mlp(context_dim, dim, goal.keypoints + 3)
        self.embed = mlp(3 * (1 + 2 * BANDS), dim, dim)

    def forward(self, context: torch.Tensor, position: torch.Tensor,
                given: torch.Tensor | GivenGoal | None = None) -> GoalReading:
        """``given``: goals the FlowDiT is given in place of the ones read (see :func:`shown_goal`); the
        reading itself is the pointer's either way."""
        out = self.pointer(context)
        k = position.shape[1]
        log_weights = torch.log_softmax(out[:, :k], dim=-1)
        goal = torch.einsum("bk,bkd->bd", log_weights.exp(), position) + out[:, k:]
        return GoalReading(goal, goal_embedding(self.embed, goal, given), log_weights)
