"""The two action denoisers: noisy action chunk (B, H, A), timestep (B,), condition (B, D) -> (B, H, A).

- :class:`ConditionalUnet1D` (``dp``): Diffusion Policy's 1D temporal UNet (Chi et al., 2023). Residual
  blocks of two Conv1d-GroupNorm-Mish layers; the condition (timestep embedding + observation features)
  scales and shifts each block's first layer (FiLM). Skip connections between the down and up paths.
- :class:`ActionDiT` (``dit``): a transformer over the H action tokens (Hou et al.'s DiT policy), each block
  self-attention + MLP modulated by the condition through adaLN-Zero.
"""

from __future__ import annotations

import torch
from torch import nn

from roboflow4d.model.layers import Attention, mlp, timestep_embedding
from roboflow4d.policy.config import PolicyConfig


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class _FiLMResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.first = _ConvBlock(c_in, c_out, kernel, groups)
        self.second = _ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond)[..., None].chunk(2, dim=1)
        return self.second(self.first(x) * scale + shift) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, config: PolicyConfig, cond_dim: int):
        super().__init__()
        dims = config.unet_dims
        k, g = config.unet_kernel, config.unet_groups
        self.time_dim = dims[0]
        self.time_mlp = nn.Sequential(nn.Linear(self.time_dim, 4 * self.time_dim), nn.Mish(),
                                      nn.Linear(4 * self.time_dim, self.time_dim))
        c = self.time_dim + cond_dim
        widths = [config.action_dim, *dims]
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            last = i == len(dims) - 1
            self.down.append(nn.ModuleList([_FiLMResBlock(a, b, c, k, g), _FiLMResBlock(b, b, c, k, g),
                                            nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]))
        self.mid = nn.ModuleList([_FiLMResBlock(dims[-1], dims[-1], c, k, g) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(list(zip(dims[:-1], dims[1:], strict=True))):
            self.up.append(nn.ModuleList([_FiLMResBlock(2 * b, a, c, k, g), _FiLMResBlock(a, a, c, k, g),
                                          nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(_ConvBlock(dims[0], dims[0], k, g), nn.Conv1d(dims[0], config.action_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.time_mlp(timestep_embedding(t, self.time_dim)), cond], dim=-1)
        h = x.transpose(1, 2)  # (B, A, H): convolutions run along the horizon
        skips = []
        for block1, block2, down in self.down:
            h = block2(block1(h, c), c)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, c)
        for block1, block2, up in self.up:
            h = up(block2(block1(torch.cat([h, skips.pop()], dim=1), c), c))
        return self.final(h).transpose(1, 2)


class _DiTBlock(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = mlp(dim, 4 * dim, dim)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = self.modulation(c)[:, None].chunk(6, dim=-1)
        x = x + g1 * self.attn(self.norm1(x) * (1 + sc1) + sh1)
        return x + g2 * self.mlp(self.norm2(x) * (1 + sc2) + sh2)


class ActionDiT(nn.Module):
    def __init__(self, config: PolicyConfig, cond_dim: int):
        super().__init__()
        d = config.dit_dim
        self.dim = d
        self.embed = nn.Linear(config.action_dim, d)
        self.position = nn.Parameter(torch.randn(config.pred_horizon, d) * 0.02)
        self.cond_mlp = mlp(cond_dim + d, d, d)
        self.blocks = nn.ModuleList(_DiTBlock(d, config.dit_heads) for _ in range(config.dit_depth))
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.out_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.out = nn.Linear(d, config.action_dim)
        for layer in (self.out_modulation[1], self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = self.cond_mlp(torch.cat([timestep_embedding(t, self.dim), cond], dim=-1))
        h = self.embed(x) + self.position[: x.shape[1]]
        for block in self.blocks:
            h = block(h, c)
        shift, scale = self.out_modulation(c)[:, None].chunk(2, dim=-1)
        return self.out(self.norm_out(h) * (1 + scale) + shift)


def build_denoiser(config: PolicyConfig, cond_dim: int) -> nn.Module:
    return ConditionalUnet1D(config, cond_dim) if config.denoiser == "dp" else ActionDiT(config, cond_dim)
