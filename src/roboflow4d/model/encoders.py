"""Vision, text and point encoders (paper §3.2), on ``transformers`` models.

Pretrained weights come from a hub id or a local folder (``ModelConfig.vision_weights`` for DINOv2,
``text_weights`` for SigLIP, which gives both the text tower and the global image embedding). Without them the
encoders are built from small configs and trained from scratch; their text tower then reads UTF-8 bytes
(:class:`ByteTokenizer`), so no vocabulary file is needed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.hub import load_pretrained
from roboflow4d.model.config import ModelConfig
from roboflow4d.model.layers import Attention, AttentionPool, fourier_features, mlp

_DINO_MEAN, _DINO_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
_SIGLIP_MEAN, _SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


class ByteTokenizer:
    """UTF-8 bytes as token ids (0 = padding, 1 = end of text, byte b -> b + 2), right-padded to a length."""

    vocab_size = 258

    def __call__(self, texts: list[str], max_length: int) -> torch.Tensor:
        ids = torch.zeros(len(texts), max_length, dtype=torch.long)
        for i, text in enumerate(texts):
            data = [b + 2 for b in text.encode("utf-8")][: max_length - 1] + [1]
            ids[i, : len(data)] = torch.tensor(data)
        return ids


def readable_instruction(config: ModelConfig, text: str, tokenizer=None) -> str:
    """The part of ``text`` a world model of ``config`` reads: ``text_max_length`` tokens of its tokenizer
    (``tokenizer``, for a model with ``text_weights``), or of bytes, the end-of-text token taking one."""
    if config.text_weights:
        if tokenizer is None:
            from transformers import AutoTokenizer

            tokenizer = load_pretrained(AutoTokenizer.from_pretrained, config.text_weights,
                                        "SigLIP tokenizer (--text-weights)")
        ids = tokenizer(text, truncation=True, max_length=config.text_max_length)["input_ids"]
        full = tokenizer(text)["input_ids"]
        return text if len(ids) == len(full) else tokenizer.decode(ids, skip_special_tokens=True)
    return byte_readable(text, config.text_max_length)


def byte_readable(text: str, max_length: int) -> str:
    """The part of ``text`` that :class:`ByteTokenizer` keeps at ``max_length`` (the end-of-text token takes one)."""
    return text.encode("utf-8")[: max_length - 1].decode("utf-8", errors="ignore")


def check_told_apart(instructions, read, what: str) -> None:
    """Refuse to train on instructions that read the same to a text encoder (``read``: instruction -> the part
    of it the encoder reads): a model trained on them could not tell their tasks apart."""
    seen: dict[str, str] = {}
    for instruction in sorted(set(instructions)):
        kept = read(instruction)
        if kept in seen:
            longest = max(len(i.encode("utf-8")) for i in instructions)
            raise RoboFlow4DError(f"{seen[kept]!r} and {instruction!r} read the same to the {what}'s text encoder "
                                  f"({kept!r}): train it with --set text_max_length={longest + 1} or more")
        seen[kept] = instruction


def report_cut(instructions, read, what: str, log=print) -> None:
    """Say, in one line, which of the training ``instructions`` the text encoder reads only in part (``read``:
    instruction -> the part it reads), when they are still told apart: never cut silently."""
    kept = {i: read(i) for i in sorted(set(instructions))}
    cut = {i: k for i, k in kept.items() if k != i}
    if cut:
        first = next(iter(cut))
        longest = max(len(i.encode("utf-8")) for i in cut)
        log(f"note: the {what}'s text encoder reads {len(cut)} of {len(set(instructions))} instructions in part, "
            f"told apart still (e.g. {first!r} as {cut[first]!r}); --set text_max_length={longest + 1} reads "
            "them whole")


def _dinov2(config: ModelConfig, hf_config: dict | None = None):
    from transformers import Dinov2Config, Dinov2Model

    if hf_config is not None:  # rebuilding a saved model: its architecture, its weights come later
        return Dinov2Model(Dinov2Config.from_dict(hf_config))
    if config.vision_weights:
        return load_pretrained(Dinov2Model.from_pretrained, config.vision_weights, "DINOv2 (--vision-weights)")
    s = config.vision
    return Dinov2Model(Dinov2Config(image_size=config.image_size, patch_size=s.patch, hidden_size=s.hidden,
                                    num_hidden_layers=s.layers, num_attention_heads=s.heads, mlp_ratio=s.mlp_ratio))


def _siglip(config: ModelConfig, hf_config: dict | None = None):
    from transformers import SiglipConfig, SiglipModel

    if hf_config is not None:
        # built from its two towers' configs: SiglipConfig.from_dict validates a default text config first, whose
        # token ids (49406, 49407) lie outside a 32000-token vocabulary, and warns about it on every load
        return SiglipModel(SiglipConfig(text_config=hf_config["text_config"], vision_config=hf_config["vision_config"],
                                        initializer_factor=hf_config.get("initializer_factor", 1.0)))
    if config.text_weights:
        return load_pretrained(SiglipModel.from_pretrained, config.text_weights, "SigLIP (--text-weights)")
    s = config.siglip
    common = dict(hidden_size=s.hidden, num_hidden_layers=s.layers, num_attention_heads=s.heads,
                  intermediate_size=s.hidden * s.mlp_ratio)
    return SiglipModel(SiglipConfig(
        text_config=dict(vocab_size=config.text_vocab_size, max_position_embeddings=config.text_max_length,
                         pad_token_id=0, bos_token_id=None, eos_token_id=1, **common),
        vision_config=dict(image_size=config.image_size, patch_size=s.patch, **common),
    ))


def resize_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """(..., 3, H, W) -> (..., 3, size, size), antialiased bilinear; unchanged when already that size."""
    if images.shape[-1] == size and images.shape[-2] == size:
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    flat = F.interpolate(flat, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return flat.view(*images.shape[:-2], size, size)


def _normalise(images: torch.Tensor, size: int, mean, std) -> torch.Tensor:
    images = resize_images(images, size)
    mean = torch.tensor(mean, device=images.device).view(1, 3, 1, 1)
    std = torch.tensor(std, device=images.device).view(1, 3, 1, 1)
    return (images - mean) / std


def _features(output) -> torch.Tensor:
    """``get_*_features`` returns a tensor in some transformers releases and a model output in others."""
    return output if isinstance(output, torch.Tensor) else output.pooler_output


class ObservationEncoder(nn.Module):
    """Images (B, n, 3, H, W) in [0, 1] and instructions -> G (B, C), context tokens L (B, M, C), text (B, C).

    Context tokens: zero-mean learnable queries attend over the DINOv2 patch tokens of all n frames (a frame
    embedding tells the frames apart). The paper initialises these queries at zero; identical queries would
    stay identical under training, so they start from N(0, 0.02) instead. With ``use_context_tokens`` off
    (the ablation), the n SigLIP global tokens serve as the context instead.
    """

    def __init__(self, config: ModelConfig, hf_configs: dict | None = None, tokenizer=None):
        super().__init__()
        self.config = config
        c = config.dim
        hf_configs = hf_configs or {}
        self.dinov2 = _dinov2(config, hf_configs.get("dinov2"))
        self.siglip = _siglip(config, hf_configs.get("siglip"))
        self.tokenizer = tokenizer  # a pretrained SigLIP's own tokenizer (loaded lazily when None)
        dino_dim = self.dinov2.config.hidden_size
        siglip_dim = self.siglip.config.vision_config.hidden_size
        text_dim = self.siglip.config.text_config.hidden_size
        self.local_proj = nn.Linear(dino_dim, c)
        self.global_proj = nn.Linear(siglip_dim, c)
        self.text_proj = nn.Linear(text_dim, c)
        self.frame_embed = nn.Parameter(torch.zeros(config.history, c))
        self.context = AttentionPool(c, config.heads, num_queries=config.num_local)
        if config.freeze_encoders:
            for module in (self.dinov2, self.siglip):
                module.requires_grad_(False)

    def _tokenize(self, texts: list[str], device) -> dict[str, torch.Tensor]:
        if self.config.text_weights:
            if self.tokenizer is None:
                from transformers import AutoTokenizer

                self.tokenizer = load_pretrained(AutoTokenizer.from_pretrained, self.config.text_weights,
                                                 "SigLIP tokenizer (--text-weights)")
            tok = self.tokenizer(texts, padding="max_length", truncation=True,
                                 max_length=self.config.text_max_length, return_tensors="pt")
            return {"input_ids": tok["input_ids"].to(device)}
        return {"input_ids": ByteTokenizer()(texts, self.config.text_max_length).to(device)}

    def readable_instruction(self, text: str) -> str:
        """The part of ``text`` this encoder reads (its tokenizer keeps ``text_max_length`` tokens)."""
        if self.config.text_weights and self.tokenizer is None:
            self._tokenize([text], "cpu")
        return readable_instruction(self.config, text, self.tokenizer)

    def encode_text(self, texts: list[str], device) -> torch.Tensor:
        return self.text_proj(_features(self.siglip.get_text_features(**self._tokenize(texts, device))))

    def encode_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> G (B, C), context (B, M, C), and the start frame's patch grid (B, C, h, w)."""
        b, n = images.shape[:2]
        flat = images.flatten(0, 1)
        size = self.config.image_size
        local = self.dinov2(pixel_values=_normalise(flat, size, _DINO_MEAN, _DINO_STD)).last_hidden_state[:, 1:]
        local = self.local_proj(local).view(b, n, -1, self.config.dim) + self.frame_embed[:n, None]
        glob = _features(self.siglip.get_image_features(pixel_values=_normalise(flat, size, _SIGLIP_MEAN,
                                                                                _SIGLIP_STD)))
        glob = self.global_proj(glob).view(b, n, self.config.dim)
        context = self.context(local.flatten(1, 2)) if self.config.use_context_tokens else glob
        side = size // self.dinov2.config.patch_size
        start_grid = local[:, -1].transpose(1, 2).reshape(b, self.config.dim, side, side)
        return glob.mean(1), context, start_grid

    def forward(self, images: torch.Tensor, texts: list[str]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> G (B, C), context (B, M, C), text (B, C), and the start frame's patch grid (B, C, h, w)."""
        glob, context, start_grid = self.encode_images(images)
        return glob, context, self.encode_text(texts, images.device), start_grid


class PointEncoder(nn.Module):
    """2D query points (B, m, 2) in pixels -> pooled token Q (B, C) and per-point embeddings (B, m, C).

    Q = MHA(learnable query, MLP(points)) as in the paper; it is zero where a sample has no points. The
    per-point embeddings are added to the FlowDiT's tokens of the same point, so that each predicted track
    knows which query point it belongs to. Three options sharpen them (all off in the ``paper`` preset):
    Fourier features of the coordinates (``point_fourier_bands``); the set's statistics beside each point
    (``point_stats``: the centroid, the spread, and the point relative to the centroid), which carry the
    gripper's apparent size and so its depth (a quadratic regression on them alone locates the gripper's
    3D centroid to ~5 mm on PushCube); and the start frame's DINOv2 patch features sampled bilinearly at
    each point (``point_image_features``): what the image shows there; and the start frame's own pixels in
    a ``point_crop`` x ``point_crop`` patch around each point, at the input resolution (the encoders see a
    resized image, 8 pixels per patch token): which part of the gripper the point is on, finely.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        c = config.dim
        self.bands = config.point_fourier_bands
        self.stats = config.point_stats
        width = 2 * (1 + 2 * self.bands) * (3 if self.stats else 1) + (2 if self.stats else 0)
        self.point_mlp = mlp(width, c, c)
        self.feature_proj = nn.Linear(c, c) if config.point_image_features else None
        self.crop_mlp = mlp(3 * config.point_crop**2, c, c) if config.point_crop else None
        self.pool = AttentionPool(c, config.heads)

    def forward(self, uv: torch.Tensor, image_hw: tuple[int, int], has_points: torch.Tensor,
                feature_map: torch.Tensor | None = None, crops: torch.Tensor | None = None):
        """``uv`` in pixels of images of size ``image_hw``; ``feature_map`` (B, C, h, w) of the start frame;
        ``crops`` (B, m, 3 * point_crop**2) from :func:`point_crops`."""
        h, w = image_hw
        grid = torch.stack([uv[..., 0] / w, uv[..., 1] / h], dim=-1) * 2.0 - 1.0  # pixel edges at +-1
        features = [fourier_features(grid, self.bands)]
        if self.stats:
            centre = grid.mean(1, keepdim=True)
            spread = grid.std(1, keepdim=True) if grid.shape[1] > 1 else torch.zeros_like(centre)
            features += [fourier_features(centre, self.bands).expand_as(features[0]),
                         fourier_features((grid - centre) / spread.clamp_min(1e-3), self.bands),
                         (spread * 10).expand_as(grid)]
        tokens = self.point_mlp(torch.cat(features, dim=-1))
        if self.feature_proj is not None:
            if feature_map is None:
                raise ValueError("point_image_features needs the start frame's feature map")
            sampled = F.grid_sample(feature_map, grid[:, :, None], mode="bilinear", align_corners=False)
            tokens = tokens + self.feature_proj(sampled[..., 0].transpose(1, 2))
        if self.crop_mlp is not None:
            if crops is None:
                raise ValueError("point_crop needs the crops of the start frame around the query points")
            tokens = tokens + self.crop_mlp(crops)
        mask = has_points.to(tokens.dtype)
        return self.pool(tokens)[:, 0] * mask[:, None], tokens * mask[:, None, None]


def point_crops(frame: torch.Tensor, uv: torch.Tensor, size: int) -> torch.Tensor:
    """The ``size`` x ``size`` pixels of ``frame`` (B, 3, H, W) centred on each point ``uv`` (B, m, 2, in
    pixels), sampled bilinearly (zeros outside the image), centred on 0.5 -> (B, m, 3 * size**2)."""
    b, _, h, w = frame.shape
    offsets = torch.arange(size, device=frame.device, dtype=frame.dtype) - (size - 1) / 2
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
    pixels = uv[:, :, None, :] + torch.stack([dx, dy], dim=-1).reshape(1, 1, -1, 2)  # (B, m, size^2, 2)
    grid = torch.stack([pixels[..., 0] / w, pixels[..., 1] / h], dim=-1) * 2.0 - 1.0
    sampled = F.grid_sample(frame - 0.5, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return sampled.permute(0, 2, 1, 3).reshape(b, uv.shape[1], -1)  # (B, m, 3 * size^2), channel-major


class PatchMemory(nn.Module):
    """The start frame's patch grid (B, C, h, w) -> tokens (B, h w, C) that carry where they are: each patch
    token plus a projection of its centre's Fourier features, in the same [-1, 1] image coordinates as the
    query points. Given to the FlowDiT's cross-attention beside the context tokens (``patch_memory``), a
    track can read off *where* in the image something is, which a camera-space flow needs."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.bands = max(config.point_fourier_bands, 1)
        self.position = nn.Linear(2 * (1 + 2 * self.bands), config.dim)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        b, c, h, w = grid.shape
        ys, xs = ((torch.arange(n, device=grid.device, dtype=grid.dtype) + 0.5) / n * 2 - 1 for n in (h, w))
        centres = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(h * w, 2)
        return grid.flatten(2).transpose(1, 2) + self.position(fourier_features(centres, self.bands))


class Perceiver3D(nn.Module):
    """Learnable 3D queries + a Perceiver Resampler over the context tokens -> T_3D (B, C), and g(c_3D).

    The MLP to T_3D reads the whole Resampler output (n_3D x C, flattened), so no query's information is
    averaged away; the projector g maps the mean-pooled 3D feature c_3D to the teacher's feature space.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        c = config.dim
        self.queries = nn.Parameter(torch.randn(config.num_3d_queries, c) * 0.02)
        self.blocks = nn.ModuleList()
        for _ in range(config.resampler_blocks):
            self.blocks.append(nn.ModuleDict(dict(
                norm_q=nn.LayerNorm(c), norm_kv=nn.LayerNorm(c), attn=Attention(c, config.heads),
                norm_ff=nn.LayerNorm(c), ff=mlp(c, 4 * c, c),
            )))
        width = config.num_3d_queries * c
        self.out = mlp(width, width, c)
        self.align = mlp(c, c, config.teacher_dim)  # the projector g to the teacher's feature space

    def forward(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.queries.expand(context.shape[0], -1, -1)
        for blk in self.blocks:
            # Flamingo's resampler: the queries attend over [context; queries]
            q = q + blk["attn"](blk["norm_q"](q), torch.cat([blk["norm_kv"](context), blk["norm_q"](q)], 1))
            q = q + blk["ff"](blk["norm_ff"](q))
        return self.out(q.flatten(1)), self.align(q.mean(1))
