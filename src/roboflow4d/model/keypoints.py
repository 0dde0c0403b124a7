"""Table keypoints: where things are in the start frame, as 3D points on the table (``table_keypoints``).

A small convolutional net turns the start frame into K heatmaps; a softmax over each heatmap's pixels and
the expected pixel under it (the spatial soft-argmax of deep spatial autoencoders, Levine et al. 2016)
give K image points. Each is lifted along its camera ray to the horizontal plane ``z = keypoint_plane_z``
(by default the height of a 4 cm cube's centre on a table at z = 0), which turns "where in the image" into
"where on the table" exactly, with the camera, instead of leaving the network to learn that map.

The keypoints become K tokens of the FlowDiT's cross-attention memory (each carries its 3D point, its
pixel and which keypoint it is) and, flattened, a term of the condition. A track can then take its goal
from the keypoint that follows the object it is going to. Nothing tells a heatmap which object to follow:
it learns that from the flow loss alone, end to end.

With ``keypoint_heights`` each keypoint also reads its height above that plane from the image (a second
map per keypoint, averaged under the same softmax): a thing seen off the table, like PickCube's goal sphere
in mid-air, is then lifted to its own height along its ray. From one view its pixel alone leaves the
height open; its apparent size is what tells it.

With ``keypoint_glimpse`` a keypoint's height is (also) read from its glimpse: the pixels of the frame in
a square centred on it, through an MLP that also knows where in the image the keypoint is. A glimpse wider
than an object sees its whole outline at the frame's own resolution, and so how large it looks, which a
heatmap's few-pixel receptive field may not.

With ``keypoint_glimpse_masks`` the glimpse MLP also reads how much of the glimpse each of a few learned
masks covers: a small per-pixel classifier of colour, its sigmoid summed over the glimpse's pixels. Such an
area is a count, the same wherever in the glimpse the object lies, and its square root is the object's
apparent width, to a fraction of a pixel: for a thing of fixed size (PickCube's goal sphere) the distance
along its ray, and so its height, is inversely proportional to that width. The MLP gets the width and its
inverse; it still has to learn which mask follows what, and the map to a height, from the losses.

With ``keypoint_oldest_frame`` the same net also finds K keypoints in the oldest frame of the history, with
their own identities; made with ``make-flows --first-frame`` that frame is the episode's first, in which the
camera may see what the arm or a carried object hides at the start frame. Both frames are lifted with the
start frame's camera, which training checks is fixed.

With ``goal_from_keypoints`` the goal is read from the keypoints directly (:class:`KeypointGoal`): a head
points at them from the condition (which atomic task this is, where the gripper is) and adds an offset; the
goal loss (``diffusion.lambda_goal``) then pulls the keypoint it points at toward the goal of each sample,
which is a much more direct signal for a heatmap than the flow loss through the FlowDiT. The goal it gives
is a memory token and a condition term of the FlowDiT. With ``diffusion.goal_spread`` the goal loss also
counts how spread the keypoints pointed at are (:func:`pointer_spread`), so that the pointer chooses one.
With ``diffusion.goal_assign_sigma`` the goal loss is instead an assignment (:func:`goal_assignment_loss`):
each goal pulls only the keypoints near it, and the pointer learns which those are. With ``goal_reader``
the goal is read by its own head instead, trained on the goal's pixel (see model/goal_reader.py).

Options, off in both presets: the paper reads objects from DINOv2 patch tokens only.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from roboflow4d.model.config import ModelConfig
from roboflow4d.model.encoders import point_crops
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


def spatial_soft_argmax(heatmaps: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """(B, K, h, w) heatmaps -> (B, K, 2) the expected pixel under each heatmap's softmax (temperature (K,))."""
    return expected_pixel(heatmap_weights(heatmaps, temperature))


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
    features: torch.Tensor  # (B, F, HIDDEN, h, w) the heatmap net's features of each frame, before its last layer


class TableKeypoints(nn.Module):
    """Frames (B, F, 3, H, W) in [0, 1] (the start frame; with ``keypoint_oldest_frame`` also the oldest
    history frame) and the start camera -> :class:`Keypoints` of F K keypoints, frame by frame."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        k, c = config.table_keypoints, config.dim
        self.plane_z = config.keypoint_plane_z
        self.heights = config.keypoint_heights
        self.net = nn.Sequential(
            nn.Conv2d(3, HIDDEN, 5, stride=2, padding=2), nn.GroupNorm(4, HIDDEN), nn.GELU(),
            nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1), nn.GroupNorm(4, HIDDEN), nn.GELU(),
            nn.Conv2d(HIDDEN, 2 * k if self.heights else k, 3, padding=1),
        )
        if self.heights:  # every keypoint starts on the plane
            nn.init.zeros_(self.net[-1].weight[k:])
            nn.init.zeros_(self.net[-1].bias[k:])
        self.glimpse_side = config.keypoint_glimpse
        masks = config.keypoint_glimpse_masks
        self.masks = mlp(3, HIDDEN, masks) if masks else None  # a colour classifier per pixel
        if self.glimpse_side:  # every keypoint starts on the plane
            self.glimpse = mlp(3 * self.glimpse_side ** 2 + 2 + 2 * masks, c, 1)
            nn.init.zeros_(self.glimpse[-1].weight)
            nn.init.zeros_(self.glimpse[-1].bias)
        self.log_temperature = nn.Parameter(torch.zeros(k))
        self.identity = nn.Parameter(torch.randn(config.keypoint_count, c) * 0.02)  # each frame's its own
        self.embed = mlp(5 * (1 + 2 * BANDS), c, c)
        self.to_condition = mlp(5 * config.keypoint_count, c, c)

    def forward(self, frames: torch.Tensor, intrinsic: torch.Tensor, extrinsic: torch.Tensor,
                position_mean: torch.Tensor, position_std: torch.Tensor) -> Keypoints:
        b = frames.shape[0]
        frame = frames.flatten(0, 1)  # (B F, 3, H, W): the same net finds K keypoints in each frame
        features = self.trunk(frame)
        maps = self.net[-1](features)
        k = self.log_temperature.shape[0]
        weights = heatmap_weights(maps[:, :k], self.log_temperature.exp())
        uv = expected_pixel(weights)
        plane_z = torch.full_like(uv[..., 0], self.plane_z)  # (B F, K), metres
        if self.heights:
            plane_z = plane_z + HEIGHT_SCALE * (weights * maps[:, k:]).sum((-2, -1))
        if self.glimpse_side:
            plane_z = plane_z + HEIGHT_SCALE * self.glimpse_height(frame, uv)
        uv, plane_z = uv.reshape(b, -1, 2), plane_z.reshape(b, -1)  # (B, F K, ...), frame by frame
        points = lift_to_plane(uv, intrinsic, extrinsic, plane_z)
        # normalised like the flows and softly bounded: a keypoint near the horizon lifts metres away
        position = COORD_BOUND * torch.tanh((points - position_mean) / position_std / COORD_BOUND)
        coords = torch.cat([position, uv * 2 - 1], dim=-1)  # (B, K, 5)
        tokens = self.embed(fourier_features(coords, BANDS)) + self.identity
        return Keypoints(tokens, self.to_condition(coords.flatten(1)), position, points, uv,
                         features.view(b, -1, *features.shape[1:]))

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
        features = [pixels, uv.detach() * 2 - 1]
        if self.masks is not None:
            features += self.mask_widths(pixels)
        return self.glimpse(torch.cat(features, dim=-1)).squeeze(-1)

    def mask_widths(self, pixels: torch.Tensor) -> list[torch.Tensor]:
        """Glimpses (B, K, 3 S^2, channel-major, centred on 0.5) -> the apparent width of what each mask
        covers in them, sqrt(area) / S, and its inverse 1 / (1 + sqrt(area)): two (B, K, M) tensors."""
        b, k, _ = pixels.shape
        colours = pixels.view(b, k, 3, -1).transpose(-1, -2)  # (B, K, S^2, 3)
        area = torch.sigmoid(self.masks(colours)).sum(2)  # (B, K, M), pixels
        width = (area + 1e-6).sqrt()
        return [width / self.glimpse_side, 1.0 / (1.0 + width)]


class GoalReading(NamedTuple):
    goal: torch.Tensor  # (B, 3) normalised: the softmax-weighted keypoint plus the offset
    embed: torch.Tensor  # (B, C) for the FlowDiT's memory and condition: of the goal, or of the one given
    log_weights: torch.Tensor  # (B, K) the pointer's log-softmax over the keypoints; goal_reader: its map's (B, h, w)
    candidates: torch.Tensor | None  # (B, K, 3) normalised: each keypoint plus the offset, the goal were it chosen
    # alone; goal_reader: None


class GivenGoal(NamedTuple):
    """Goals given to the FlowDiT in training (``diffusion.goal_teacher_error``): the true goals (B, 3,
    normalised; a row of NaN: the one read) moved toward the goals read by ``error_scale`` (B,) times the
    reading's own error."""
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


class KeypointGoal(nn.Module):
    """The goal read from the keypoints: context (B, D) and keypoint positions (B, K, 3, normalised) ->
    a :class:`GoalReading`: the goal (a softmax-weighted keypoint plus an offset, both from the context),
    its embedding for the FlowDiT, and what the goal's losses need (:func:`pointer_spread`,
    :func:`goal_assignment_loss`)."""

    def __init__(self, config: ModelConfig, context_dim: int):
        super().__init__()
        k, c = config.keypoint_count, config.dim
        self.pointer = mlp(context_dim, c, k + 3)
        self.embed = mlp(3 * (1 + 2 * BANDS), c, c)

    def forward(self, context: torch.Tensor, position: torch.Tensor,
                given: torch.Tensor | GivenGoal | None = None) -> GoalReading:
        """``given`` (B, 3, normalised, or a :class:`GivenGoal`): the goals the FlowDiT is given in place of
        the ones read (a row of NaN: the one read; see :func:`shown_goal`); the reading itself, ``goal``
        included, is the pointer's either way."""
        out = self.pointer(context)
        k = position.shape[1]
        log_weights = torch.log_softmax(out[:, :k], dim=-1)
        offset = out[:, k:]
        goal = torch.einsum("bk,bkd->bd", log_weights.exp(), position) + offset
        embed = self.embed(fourier_features(shown_goal(goal, given) / COORD_BOUND, BANDS))
        return GoalReading(goal, embed, log_weights, position + offset[:, None])


def pointer_spread(log_weights: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """(B,) the pointer's spread: sum_k w_k |c_k - sum_j w_j c_j|^2 with the candidates held fixed (no
    gradient reaches the keypoints through it). |goal - target|^2 + spread is then the pointer's expected
    squared error over the keypoints, sum_k w_k |c_k - target|^2, as the pointer's weights see it, while the
    keypoints are pulled only through the goal: were they not held, every keypoint the pointer weighs would
    be pulled toward each goal, and they all collapse onto one point (measured)."""
    weights, held = log_weights.exp(), candidates.detach()
    mean = torch.einsum("bk,bkd->bd", weights, held)
    return (weights * (held - mean[:, None]).square().sum(-1)).sum(-1)


def goal_responsibilities(log_weights: torch.Tensor, candidates: torch.Tensor, target: torch.Tensor,
                          scale: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, K) how much each keypoint answers for each sample's goal (no gradient): the posterior of a
    mixture whose components are the candidates (B, K, 3, normalised), each an isotropic Gaussian of
    ``sigma`` metres (``scale`` (3,): metres per normalised unit), weighted by the pointer."""
    error = ((candidates - target[:, None]) * scale).square().sum(-1)  # (B, K), metres^2
    return torch.softmax(log_weights - error / (2 * sigma ** 2), dim=-1).detach()


def goal_assignment_loss(log_weights: torch.Tensor, candidates: torch.Tensor, target: torch.Tensor,
                         scale: torch.Tensor, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The goal's loss by assignment, an EM step on the mixture of :func:`goal_responsibilities`: -> (the
    responsibility-weighted squared error of the candidates, which pulls each keypoint (and the offset)
    only toward the goals it answers for, (B,); the pointer's cross-entropy to the responsibilities, (B,)).
    With a small ``sigma`` each goal is answered by the keypoint nearest it, which must then be at the
    goal itself, its height included, instead of a mixture of several standing in for it."""
    resp = goal_responsibilities(log_weights, candidates, target, scale, sigma)
    error = (candidates - target[:, None]).square().sum(-1)  # (B, K), normalised like the goal loss
    return (resp * error).sum(-1), -(resp * log_weights).sum(-1)
