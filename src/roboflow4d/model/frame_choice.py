"""A goal reader for each of two frames, and a gate that chooses between them
(``goal_reader_frame="either"``).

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
        use_start = (self.gate_logit(log_weights) > 0)[:, None]
        return GoalReading(torch.where(use_start, new.goal, old.goal), torch.where(use_start, new.embed, old.embed),
                           log_weights, torch.stack([old.goal, new.goal], 1))

    def gate_logit(self, log_weights: torch.Tensor) -> torch.Tensor:
        """(B,) > 0 where the start frame's reading is chosen, from both maps' log-weights (B, 2, h, w;
        the oldest frame's first), which it does not train."""
        return self.gate(log_weights.detach().flatten(2).max(-1).values).squeeze(-1)

    def chosen_map(self, log_weights: torch.Tensor) -> torch.Tensor:
        """(B, h, w) the log-weights of the chosen reader's map, from both (B, 2, h, w)."""
        use_start = (self.gate_logit(log_weights) > 0).long()
        return log_weights[torch.arange(len(log_weights)), use_start]


def read_map(reader: nn.Module, log_weights: torch.Tensor) -> torch.Tensor:
    """(B, h, w) the log-weights of the map whose reading a goal reader gives: its own, or an
    :class:`EitherReader`'s chosen one of both (B, 2, h, w)."""
    return reader.chosen_map(log_weights) if isinstance(reader, EitherReader) else log_weights


def gate_loss(reader: EitherReader, log_weights: torch.Tensor, goals: torch.Tensor,
              target: torch.Tensor) -> torch.Tensor:
    """(B,) the gate's cross-entropy toward the reading nearer the true goal: both maps' log-weights
    (B, 2, h, w), both readings (B, 2, 3) and the true goals (B, 3), all normalised alike."""
    error = (goals.detach() - target[:, None]).square().sum(-1)  # (B, 2)
    start_nearer = (error[:, 1] < error[:, 0]).to(goals.dtype)
    return nn.functional.binary_cross_entropy_with_logits(reader.gate_logit(log_weights), start_nearer,
                                                          reduction="none")
