"""What the policy conditions on: camera views, proprioception, language, and the flow plan.

- :class:`ImageEncoder`: a small GroupNorm CNN (``cnn``, the CPU preset) or ResNet-18 from ``transformers``
  with every BatchNorm replaced by GroupNorm as in Diffusion Policy (``resnet18``; no torchvision needed),
  followed by a spatial softmax: the expected image position of each feature channel, which keeps *where*
  things are (a global average pool would throw it away).
- :class:`TextEncoder`: the mean of learned byte embeddings of the instruction (enough to tell tasks apart).
- :class:`FlowEncoder`: an MLP over each plan point (x, y, z and keyframe features), then attention pooling
  over all points and keyframes with one learned query. Pooling is a symmetric function of the tokens, so
  f_flow does not depend on the order of the points. A learned token stands in when there is no plan.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from roboflow4d.hub import load_pretrained
from roboflow4d.model.encoders import ByteTokenizer
from roboflow4d.model.layers import AttentionPool, fourier_features, mlp
from roboflow4d.policy.config import PolicyConfig


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) feature maps -> (B, 2C) expected (x, y) in [-1, 1] of each channel's softmax."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        weights = x.flatten(2).softmax(-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        return torch.cat([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=-1)


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(8, c_out), nn.Mish())


def _batchnorm_to_groupnorm(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm2d by GroupNorm(C / 16 groups), in place (Diffusion Policy's recipe)."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(max(child.num_features // 16, 1), child.num_features))
        else:
            _batchnorm_to_groupnorm(child)
    return module


def _resnet18(weights: str | None, hf_config: dict | None = None) -> nn.Module:
    from transformers import ResNetConfig, ResNetModel

    if hf_config is not None:  # rebuilding a saved policy: its architecture; the weights come later
        net = ResNetModel(ResNetConfig.from_dict(hf_config))
    elif weights:
        net = load_pretrained(ResNetModel.from_pretrained, weights, "ResNet-18 (--vision-weights)")
    else:
        net = ResNetModel(ResNetConfig(embedding_size=64, hidden_sizes=[64, 128, 256, 512], depths=[2, 2, 2, 2],
                                       layer_type="basic", hidden_act="relu", downsample_in_first_stage=False))
    return _batchnorm_to_groupnorm(net)


_MEAN, _STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """Images (B, 3, H, W) in [0, 1] -> features (B, vision_dim)."""

    def __init__(self, config: PolicyConfig, resnet_config: dict | None = None):
        super().__init__()
        self.size = config.image_size
        if config.vision == "cnn":
            self.backbone = nn.Sequential(_conv(3, 32, 2), _conv(32, 64, 2), _conv(64, 64, 1))
            channels = 64
            self.resnet = False
        else:
            self.backbone = _resnet18(config.vision_weights, resnet_config)
            channels = self.backbone.config.hidden_sizes[-1]
            self.resnet = True
        self.pool = SpatialSoftmax()
        self.proj = nn.Linear(2 * channels, config.vision_dim)
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-2:] != (self.size, self.size):
            images = F.interpolate(images, size=(self.size, self.size), mode="bilinear", antialias=True,
                                   align_corners=False)
        x = (images - self.mean) / self.std
        x = self.backbone(pixel_values=x).last_hidden_state if self.resnet else self.backbone(x)
        return self.proj(self.pool(x))


class TextEncoder(nn.Module):
    """Instructions -> (B, dim): each byte's embedding plus its position's, through a small per-byte MLP, then
    averaged over the bytes (padding excluded). The positions make it read order: a plain mean of byte
    embeddings reads "stack the left bowl on the right bowl" as "stack the right bowl on the left bowl"
    (two LIBERO-90 tasks)."""

    def __init__(self, dim: int, max_length: int):
        super().__init__()
        self.max_length = max_length
        self.embed = nn.Embedding(ByteTokenizer.vocab_size, dim, padding_idx=0)
        self.position = nn.Embedding(max_length, dim)
        self.mix = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, texts: list[str]) -> torch.Tensor:
        ids = ByteTokenizer()(texts, self.max_length).to(self.embed.weight.device)
        kept = (ids > 0).unsqueeze(-1).float()
        tokens = self.mix(self.embed(ids) + self.position.weight[: ids.shape[1]])
        return (tokens * kept).sum(1) / kept.sum(1).clamp(min=1.0)


class FlowEncoder(nn.Module):
    """Normalised plans (B, N, K, 3) -> f_flow (B, flow_dim); ``has_plan`` False -> the learned no-plan token."""

    bands = 4

    def __init__(self, config: PolicyConfig):
        super().__init__()
        d = config.flow_dim
        self.num_keyframes = config.num_keyframes
        self.point_mlp = mlp(3 * (1 + 2 * self.bands) + 1, d, d)
        self.pool = AttentionPool(d, heads=4 if d % 4 == 0 else 1)
        self.no_plan = nn.Parameter(torch.zeros(d))

    def forward(self, plan: torch.Tensor, has_plan: torch.Tensor) -> torch.Tensor:
        b, n, k, _ = plan.shape
        phase = torch.linspace(0, 1, k, device=plan.device, dtype=plan.dtype).view(1, 1, k, 1).expand(b, n, k, 1)
        tokens = self.point_mlp(torch.cat([fourier_features(plan, self.bands), phase], dim=-1))
        pooled = self.pool(tokens.flatten(1, 2))[:, 0]
        return torch.where(has_plan[:, None], pooled, self.no_plan.expand_as(pooled))
