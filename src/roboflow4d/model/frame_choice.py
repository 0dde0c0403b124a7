"""Goal readings of two frames, and which one the FlowDiT gets: a reader for each and a gate
(``goal_reader_frame="either"``), or one reader of the oldest frame that falls back on the start frame
where its map is flat (``goal_reader_fallback_peak``, with ``goal_reader_start_height`` a glimpse head of
the start frame's own).

PickCube's goal sphere is seen best in the episode's first frame (the oldest history frame of flows made
by ``make-flows --first-frame``), but there the arm at rest hides it in about a third of episodes, and a
reader of that frame is lost on those (13.6 cm off on held-out carries, against 2.7 cm where it sees the
sphere). The start frame often shows it then. One map over the cells of both frames
(``goal_reader_frame="both"``) measured worse: its glimpse head, fed both frames' glimpses, read the
height of neither. Here each frame has its own :class:`~roboflow4d.model.goal_reader.GoalReader`, trained
on every sample as a single reader is, and a gate reads how sure each reader's map is (the log of its
largest cell's probability) and chooses which reading the FlowDiT gets: a logistic regression, trained
(``diffusion.lambda_goal`` times its cross-entropy) toward whichever reading is the nearer to the true
goal. Its inputs are detached: the gate learns to trust the maps, not to change them.

Goal views (``train-flow --goal-views``) are renders of the first frame: they train the oldest frame's
reader only.

Measured worse on PickCube too (docs/results/flow_model.md): the gate came to choose the start frame's
reading nearly always, and the oldest frame's reader, trained beside the other, read worse than a single
reader does.

The fallback (:func:`read_oldest_or_start`) changes nothing in training: the reader reads the oldest frame
as before, and in planning reads the start frame too, with the same map. Where the oldest frame's map is
flat (its largest cell below the threshold) and the start frame's is more peaked, the start frame's
reading is the goal. On held-out PickCube carries that map finds the sphere in the start frame (within
about a pixel where only that frame shows it), but a glimpse head trained on first frames misreads the
start frame's height, hence ``goal_reader_start_height``.
"""

from __future__ import annotations

import torch
from torch import nn

from roboflow4d.model.config import ModelConfig
from roboflow4d.model.goal_reader import GoalReader
from roboflow4d.model.keypoints import GivenGoal, GoalReading

GATE_BIAS = -2.0  # the gate starts with the oldest frame's reading (the start frame's at sigmoid(-2) = 0.12)


class EitherReader(nn.Module):
    """The keypoint net's features of the start frame and the oldest (B, 2, HIDDEN, h, w, in that order),
    those frames (B, 2, 3, H, W), the camera and the context -> a :class:`GoalReading` whose goal and
    embedding are the chosen reader's, whose log-weights are both readers' maps (B, 2, h, w) and whose
    candidates are both readers' goals (B, 2, 3): the oldest frame's first, then the start frame's. One
    frame's features (B, HIDDEN, h, w) and frame (B, 3, H, W) are read by the oldest frame's reader alone."""

    def __init__(self, config: ModelConfig, context_dim: int):
        super().__init__()
        self.oldest = GoalReader(config, context_dim)
        self.start = GoalReader(config, context_dim)
        self.gate = nn.Linear(2, 1)
        nn.init.zeros_(self.gate.weight)
        nn.init.constant_(self.gate.bias, GATE_BIAS)

    @property
    def offset(self) -> torch.Tensor:
        return self.oldest.offset

    def forward(self, features: torch.Tensor, frame: torch.Tensor, intrinsic: torch.Tensor,
                extrinsic: torch.Tensor, context: torch.Tensor, position_mean: torch.Tensor,
                position_std: torch.Tensor, given: torch.Tensor | GivenGoal | None = None,
                glimpse_at: torch.Tensor | None = None, glimpse_shift: torch.Tensor | None = None) -> GoalReading:
        rest = (intrinsic, extrinsic, context, position_mean, position_std, given, glimpse_at, glimpse_shift)
        if features.dim() == 4:
            return self.oldest(features, frame, *rest)
        old = self.oldest(features[:, 1], frame[:, 1], *rest)
        new = self.start(features[:, 0], frame[:, 0], *rest)
        log_weights = torch.stack([old.log_weights, new.log_weights], 1)
        return chosen_reading(old, new, log_weights, self.gate_logit(log_weights) > 0)

    def gate_logit(self, log_weights: torch.Tensor) -> torch.Tensor:
        """(B,) > 0 where the start frame's reading is chosen, from both maps' log-weights (B, 2, h, w;
        the oldest frame's first), which it does not train."""
        return self.gate(log_weights.detach().flatten(2).max(-1).values).squeeze(-1)


def read_oldest_or_start(reader: GoalReader, features: torch.Tensor, frame: torch.Tensor,
                         *rest) -> GoalReading:
    """A reader of the oldest frame that falls back on the start frame (``goal_reader_fallback_peak``):
    the keypoint net's features of the start frame and the oldest (B, 2, HIDDEN, h, w, in that order),
    those frames (B, 2, 3, H, W) and the rest of :meth:`GoalReader.forward`'s arguments -> a
    :class:`GoalReading` whose goal and embedding are the start frame's reading where
    :func:`falls_back` says so and the oldest frame's elsewhere; its log-weights are both maps (B, 2, h,
    w) and its candidates both goals (B, 2, 3), the oldest frame's first, as an :class:`EitherReader`'s.
    The same map reads both frames; the start frame's height is read by its own glimpse head where
    there is one (``goal_reader_start_height``)."""
    old = reader(features[:, 1], frame[:, 1], *rest)
    new = reader(features[:, 0], frame[:, 0], *rest, start_frame=True)
    log_weights = torch.stack([old.log_weights, new.log_weights], 1)
    return chosen_reading(old, new, log_weights, falls_back(log_weights, reader.fallback_peak))


def chosen_reading(old: GoalReading, new: GoalReading, log_weights: torch.Tensor,
                   use_start: torch.Tensor) -> GoalReading:
    """One reading of the oldest frame's (``old``) and the start frame's (``new``): the goal and embedding
    of ``new`` where ``use_start`` (B,) and of ``old`` elsewhere, both maps' ``log_weights`` (B, 2, h, w)
    and both goals as candidates (B, 2, 3), the oldest frame's first."""
    use_start = use_start[:, None]
    return GoalReading(torch.where(use_start, new.goal, old.goal), torch.where(use_start, new.embed, old.embed),
                       log_weights, torch.stack([old.goal, new.goal], 1))


def falls_back(log_weights: torch.Tensor, threshold: float) -> torch.Tensor:
    """(B,) True where the start frame's reading replaces the oldest frame's: the oldest frame's map
    (``log_weights[:, 0]``, of both maps' (B, 2, h, w)) is flat, its largest cell's probability below
    ``threshold``, and the start frame's is more peaked."""
    peak = log_weights.flatten(2).max(-1).values.exp()  # (B, 2)
    return (peak[:, 0] < threshold) & (peak[:, 1] > peak[:, 0])


def start_chosen(reader: nn.Module, log_weights: torch.Tensor) -> torch.Tensor:
    """(B,) True where a goal reader's reading is the start frame's, from its log-weights: both maps'
    (B, 2, h, w) of an :class:`EitherReader` (its gate's choice) or of a reader that falls back on the
    start frame (:func:`falls_back`); one map's (B, h, w): of one frame, never chosen between."""
    if log_weights.dim() == 3:
        return torch.zeros(len(log_weights), dtype=torch.bool, device=log_weights.device)
    if isinstance(reader, EitherReader):
        return reader.gate_logit(log_weights) > 0
    return falls_back(log_weights, reader.fallback_peak)


def read_map(reader: nn.Module, log_weights: torch.Tensor) -> torch.Tensor:
    """(B, h, w) the log-weights of the map whose reading a goal reader gives: its own, or the chosen one
    of both (B, 2, h, w; :func:`start_chosen`)."""
    if log_weights.dim() == 3:
        return log_weights
    return log_weights[torch.arange(len(log_weights)), start_chosen(reader, log_weights).long()]


def gate_loss(reader: EitherReader, log_weights: torch.Tensor, goals: torch.Tensor,
              target: torch.Tensor) -> torch.Tensor:
    """(B,) the gate's cross-entropy toward the reading nearer the true goal: both maps' log-weights
    (B, 2, h, w), both readings (B, 2, 3) and the true goals (B, 3), all normalised alike."""
    error = (goals.detach() - target[:, None]).square().sum(-1)  # (B, 2)
    start_nearer = (error[:, 1] < error[:, 0]).to(goals.dtype)
    return nn.functional.binary_cross_entropy_with_logits(reader.gate_logit(log_weights), start_nearer,
                                                          reduction="none")
