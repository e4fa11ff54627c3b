"""Noise schedule, forward noising of poses, and the denoising score-matching loss (docs/design.md#conventions).

Poses are perturbed on SO(3) × R³: ``R̃ = R Exp(ε_ω)`` (right, i.e. body frame) and
``t̃ = t + ε_t``, with ``ε = std(t)·scale·z`` and ``z ~ N(0, I₆)``. The network's raw output
``f = std·scale·s`` should be ``−z``; the loss is ``Σ (f + z)²``, whose value is 1 per dimension
when the network predicts zero.

Example:
    >>> round(float(marginal_std(torch.tensor(1.0))), 4)
    0.7355
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from model.network.config import DiffusionConfig
from model.se3 import so3_exp


def marginal_std(t: torch.Tensor, sigma: float = 0.5) -> torch.Tensor:
    """``std(t) = sqrt((σ^{2t} − 1) / (2 ln σ))`` of the VE-SDE ``dx = σ^t dw``. Any shape."""
    return torch.sqrt((sigma ** (2.0 * t) - 1.0) / (2.0 * math.log(sigma)))


def noise_scales(t: torch.Tensor, config: DiffusionConfig) -> torch.Tensor:
    """Per-dimension noise std ``[std·s_t ×3, std·s_ω ×3]``. ``t (B,) -> (B, 6)``."""
    std = marginal_std(t, config.sigma)[:, None]
    scale = torch.tensor(
        [config.translation_scale] * 3 + [config.rotation_scale] * 3, dtype=std.dtype, device=std.device
    )
    return std * scale


def sample_times(
    n: int, config: DiffusionConfig, generator: torch.Generator | None = None, power: float = 1.0
) -> torch.Tensor:
    """Diffusion times ``t = t_min + (t_max − t_min)·u^power``, ``u ~ U(0, 1)``; ``power = 1`` is
    the paper's uniform draw. ``-> (n,)``."""
    u = torch.rand(n, generator=generator) ** power
    return config.t_min + (config.t_max - config.t_min) * u


def perturb(
    R: torch.Tensor, t: torch.Tensor, time: torch.Tensor, config: DiffusionConfig, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Noisy poses around ``(R (B,3,3), t (B,3))`` at times ``time (B,)``.

    Returns ``R̃ (B,3,3)``, ``t̃ (B,3)`` and the standard-normal draw ``z (B,6)`` as ``[z_t, z_ω]``.
    """
    z = torch.randn(R.shape[0], 6, generator=generator, dtype=R.dtype).to(R.device)
    eps = noise_scales(time, config).to(R.dtype) * z
    return R @ so3_exp(eps[:, 3:]), t + eps[:, :3], z


@dataclass(frozen=True)
class DSMLoss:
    """The DSM loss and its parts; ``translation`` and ``rotation`` are means per dimension, so
    each is 1.0 for a network that predicts zero."""

    total: torch.Tensor
    translation: torch.Tensor
    rotation: torch.Tensor


def dsm_loss(raw_score: torch.Tensor, z: torch.Tensor, rotation_weight: float = 1.0) -> DSMLoss:
    """``raw_score = std·scale·s (B, 6)``, ``z (B, 6)``. The total is the paper's
    ``mean_b Σ_6 (f + z)²``, with the rotation terms weighted by ``rotation_weight``."""
    sq = (raw_score + z) ** 2
    translation = sq[:, :3].mean()
    rotation = sq[:, 3:].mean()
    return DSMLoss(total=3.0 * (translation + rotation_weight * rotation), translation=translation, rotation=rotation)
