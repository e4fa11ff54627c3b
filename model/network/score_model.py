"""The score model: a VN encoder for scene and object clouds, and the score head.

As in the paper, one encoder serves both clouds; a model adapted to sensors
(:mod:`model.training.scene_adapt`, ``ModelConfig.scene_encoder``) gives scene clouds an encoder of their own.

Everything here works in the network frame: lengths in ``cloud.unit_m`` (0.5 m), origin at the
scene cloud's mean. :mod:`model.inference.estimator` converts from and to metres in the camera frame.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from model.network.config import ModelConfig
from model.network.diffusion import noise_scales
from model.network.encoder import VNEncoder, equivariant_latent
from model.network.score_net import PairedMLP, ScoreNet


class ScoreModel(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.encoder = VNEncoder(config.encoder)
        self.scene_encoder = VNEncoder(config.encoder) if config.scene_encoder else None
        self.score_net = ScoreNet(config.score_net, config.encoder.latent_vectors)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """SE(3)-equivariant latent of object clouds (renders). ``(B, N, 3) -> (B, D, 3)``."""
        return equivariant_latent(self.encoder, points)

    def encode_scene(self, points: torch.Tensor) -> torch.Tensor:
        """SE(3)-equivariant latent of observed scene clouds, by the scene's own encoder where the
        model has one. ``(B, N, 3) -> (B, D, 3)``."""
        encoder = self.encoder if self.scene_encoder is None else self.scene_encoder
        return equivariant_latent(encoder, points)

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


def encoders(model: ScoreModel, compile: bool = False) -> tuple[Callable[[torch.Tensor], torch.Tensor],
                                                             Callable[[torch.Tensor], torch.Tensor]]:
    """``(encode, encode_scene)`` of ``model``, each ``torch.compile``d where ``compile``. A model
    without a scene encoder gets one function for both, so it compiles once."""
    wrap = (lambda f: torch.compile(f, dynamic=False)) if compile else (lambda f: f)
    encode = wrap(model.encode)
    return encode, encode if model.scene_encoder is None else wrap(model.encode_scene)
