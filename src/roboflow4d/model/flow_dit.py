"""FlowDiT: a diffusion transformer over point tracks (B, N, K, 3), conditioned by adaLN-Zero.

Each block: attention across keyframes (per point), attention across points (per keyframe), cross-attention
to the context tokens, and an MLP. Shift/scale/gate of the three modulated sub-layers and the gate of the
cross-attention (10 x C numbers) come from the condition T_cond + timestep embedding (4C), as in the
release. Gates start at zero, so every block starts as the identity (adaLN-Zero, Peebles & Xie).
"""

from __future__ import annotations

import torch
from torch import nn

from roboflow4d.model.config import ModelConfig
from roboflow4d.model.layers import Attention, mlp


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None, None]) + shift[:, None, None]


class FlowDiTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: int, cond_dim: int):
        super().__init__()
        self.norm_time = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn_time = Attention(dim, heads)
        self.norm_points = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn_points = Attention(dim, heads)
        self.norm_cross = nn.LayerNorm(dim, eps=1e-6)
        self.attn_cross = Attention(dim, heads)
        self.norm_mlp = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = mlp(dim, mlp_ratio * dim, dim)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 10 * dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        b, n, k, c = x.shape
        (sh_t, sc_t, g_t, sh_p, sc_p, g_p, g_x, sh_m, sc_m, g_m) = self.modulation(cond).chunk(10, dim=-1)
        h = _modulate(self.norm_time(x), sh_t, sc_t).reshape(b * n, k, c)
        x = x + g_t[:, None, None] * self.attn_time(h).view(b, n, k, c)
        h = _modulate(self.norm_points(x), sh_p, sc_p).transpose(1, 2).reshape(b * k, n, c)
        x = x + g_p[:, None, None] * self.attn_points(h).view(b, k, n, c).transpose(1, 2)
        h = self.norm_cross(x).reshape(b, n * k, c)
        x = x + g_x[:, None, None] * self.attn_cross(h, memory).view(b, n, k, c)
        return x + g_m[:, None, None] * self.mlp(_modulate(self.norm_mlp(x), sh_m, sc_m))


class FlowDiT(nn.Module):
    """v-prediction network: noisy normalised flow (B, N, K, 3) -> v (B, N, K, 3)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        c = config.dim
        cond_dim = 4 * c
        self.embed = nn.Linear(3, c)
        self.keyframe_embed = nn.Parameter(torch.randn(config.num_keyframes, c) * 0.02)
        self.time_mlp = mlp(c, cond_dim, cond_dim)
        self.blocks = nn.ModuleList(FlowDiTBlock(c, config.heads, config.mlp_ratio, cond_dim)
                                    for _ in range(config.depth))
        self.norm_out = nn.LayerNorm(c, elementwise_affine=False, eps=1e-6)
        self.out_modulation = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 2 * c))
        self.out = nn.Linear(c, 3)  # the output projector
        for layer in (self.out_modulation[1], self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, t_embed: torch.Tensor, cond: torch.Tensor, memory: torch.Tensor,
                point_embed: torch.Tensor) -> torch.Tensor:
        """``t_embed`` (B, C) sinusoidal timestep; ``cond`` (B, 4C); ``memory`` (B, M, C); ``point_embed``
        (B, N, C) added to every keyframe of its point."""
        h = self.embed(x) + self.keyframe_embed[None, None] + point_embed[:, :, None]
        c = cond + self.time_mlp(t_embed)
        for block in self.blocks:
            h = block(h, c, memory)
        shift, scale = self.out_modulation(c).chunk(2, dim=-1)
        return self.out(_modulate(self.norm_out(h), shift, scale))
