"""The score model: one shared VN encoder for scene and object, and the score head.

Everything here works in the network frame: lengths in ``cloud.unit_m`` (0.5 m), origin at the
scene cloud's mean. :mod:`model.engine` converts from and to metres in the camera frame.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .diffusion import noise_scales
from .encoder import VNEncoder, equivariant_latent
from .score_net import PairedMLP, ScoreNet


class ScoreModel(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.encoder = VNEncoder(config.encoder)
        self.score_net = ScoreNet(config.score_net, config.encoder.latent_vectors)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """SE(3)-equivariant latent of clouds. ``(B, N, 3) -> (B, D, 3)``."""
        return equivariant_latent(self.encoder, points)

    def raw_score(
        self, z_s: torch.Tensor, z_o: torch.Tensor, R: torch.Tensor, t: torch.Tensor, time: torch.Tensor,
        paired: PairedMLP | None = None,
    ) -> torch.Tensor:
        """The head's output ``f = std·scale·s (B, 6)``, which DSM trains towards ``−z``; ``paired``:
        the split heads evaluated as one (``score_net.paired_heads()``, inference)."""
        return self.score_net(z_s, z_o, R, t, time, noise_scales(time, self.config.diffusion).to(z_s.dtype), paired)

    def score(
        self, z_s: torch.Tensor, z_o: torch.Tensor, R: torch.Tensor, t: torch.Tensor, time: torch.Tensor,
        paired: PairedMLP | None = None,
    ) -> torch.Tensor:
        """The score ``s (B, 6) = [s_t, s_ω]`` of the noisy pose distribution at ``(R, t)``."""
        f = self.raw_score(z_s, z_o, R, t, time, paired)
        return f / noise_scales(time, self.config.diffusion).to(f.dtype)
