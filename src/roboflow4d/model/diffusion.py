"""v-prediction diffusion on diffusers schedulers: training targets, losses, and guided sampling.

With ᾱ_t the cumulative signal level: x_t = sqrt(ᾱ_t) x0 + sqrt(1 - ᾱ_t) ε and
v_t = sqrt(ᾱ_t) ε - sqrt(1 - ᾱ_t) x0, so x0 = sqrt(ᾱ_t) x_t - sqrt(1 - ᾱ_t) v_t.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from roboflow4d.model.config import DiffusionConfig


def _scheduler_kwargs(config: DiffusionConfig) -> dict:
    return dict(num_train_timesteps=config.train_timesteps, beta_schedule=config.beta_schedule,
                beta_start=config.beta_start, beta_end=config.beta_end, prediction_type="v_prediction")


def training_scheduler(config: DiffusionConfig):
    from diffusers import DDPMScheduler

    return DDPMScheduler(**_scheduler_kwargs(config), clip_sample=False)


def sampling_scheduler(config: DiffusionConfig):
    spacing = config.timestep_spacing
    if config.sampler == "dpm":
        from diffusers import DPMSolverMultistepScheduler

        return DPMSolverMultistepScheduler(**_scheduler_kwargs(config), algorithm_type="dpmsolver++",
                                           timestep_spacing=spacing)
    from diffusers import DDIMScheduler

    return DDIMScheduler(**_scheduler_kwargs(config), clip_sample=False, set_alpha_to_one=True,
                         timestep_spacing=spacing)


def predicted_x0(x_t: torch.Tensor, v: torch.Tensor, alphas_cumprod: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    a = alphas_cumprod.to(x_t.device)[t].view(-1, *([1] * (x_t.dim() - 1)))
    return a.sqrt() * x_t - (1 - a).sqrt() * v


def weighted_v_loss(v_pred: torch.Tensor, v_target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Σ w (v̂ - v)² / Σ w over (B, N, K, 3), with per-(point, keyframe) weights w (B, N, K) in [0, 1]."""
    w = weight[..., None].expand_as(v_pred)
    return (w * (v_pred - v_target) ** 2).sum() / w.sum().clamp_min(1e-8)


def smoothness_loss(x0: torch.Tensor, eps: float) -> torch.Tensor:
    """Charbonnier penalty of the second difference over keyframes, shifted so that it is 0 at Δ² = 0."""
    second = x0[:, :, 2:] - 2 * x0[:, :, 1:-1] + x0[:, :, :-2]
    return (torch.sqrt((second**2).sum(-1) + eps**2) - eps).mean()


def alignment_loss(projected: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """1 - cosine similarity between g(c_3D) and the teacher feature (the release's cosine form)."""
    return (1 - torch.nn.functional.cosine_similarity(projected, teacher, dim=-1)).mean()


def guided(v_cond: torch.Tensor, v_uncond: torch.Tensor, w: float) -> torch.Tensor:
    """Classifier-free guidance: (1 + w) v_c - w v_∅."""
    return (1 + w) * v_cond - w * v_uncond


@torch.no_grad()
def sample(denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], shape: tuple[int, ...],
           scheduler, steps: int, *, generator: torch.Generator | None = None,
           device: torch.device | str = "cpu") -> torch.Tensor:
    """Run ``scheduler`` (from :func:`sampling_scheduler`, built once and reused: ``set_timesteps`` resets
    it) from Gaussian noise; ``denoise(x_t, t)`` returns the (guided) v for a batch."""
    scheduler.set_timesteps(steps, device=device)
    x = torch.randn(shape, generator=generator, device=device)
    for t in scheduler.timesteps:
        v = denoise(x, t.expand(shape[0]))
        x = scheduler.step(v, t, x).prev_sample
    return x
