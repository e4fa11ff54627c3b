"""The score head: time embedding, feature MLP and decoder (docs/design.md#the-score-head).

Inputs are the scene latent ``z_s (B, D, 3)``, the object latent ``z_o (B, D, 3)`` rendered at the
noisy pose ``H̃ = (R̃, t̃)``, and the diffusion time. The head returns the raw score
``f (B, 6) = [f_t, f_ω]``, to be divided by the per-dimension noise std: ``f_t`` is a camera-frame
translation, ``f_ω`` a body-frame rotation (the noise is applied as ``R̃ = R Exp(ε_ω)``).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from model.network.config import ScoreNetConfig
from model.se3 import se3_log


class FourierTimeEmbedding(nn.Module):
    """Fixed Gaussian Fourier features of ``t``, then linear + SiLU. ``(B,) -> (B, dim)``."""

    def __init__(self, dim: int, scale: float):
        super().__init__()
        # A fixed random projection: part of the checkpoint, never trained.
        self.register_buffer("frequencies", torch.randn(dim // 2) * scale)
        self.proj = nn.Linear(2 * (dim // 2), dim)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angle = 2.0 * math.pi * t[:, None] * self.frequencies[None, :]
        return nn.functional.silu(self.proj(torch.cat([angle.sin(), angle.cos()], dim=-1)))


def mlp(d_in: int, config: ScoreNetConfig, d_out: int) -> nn.Sequential:
    """Feature MLP (ReLU + dropout), a feature layer, then the LayerNorm decoder down to ``d_out``."""
    layers: list[nn.Module] = []
    for width in config.feature_layers:
        layers += [nn.Linear(d_in, width), nn.ReLU(), nn.Dropout(config.dropout)]
        d_in = width
    layers += [nn.Linear(d_in, config.feature_dim), nn.ReLU()]
    d_in = config.feature_dim
    for width in config.decoder_layers:
        layers += [nn.Linear(d_in, width), nn.LayerNorm(width), nn.ReLU()]
        d_in = width
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


class PairedMLP:
    """Two MLPs of one shape (:func:`mlp`), evaluated together: each layer of both is one batched
    product (``baddbmm`` over a stacked pair of weights) instead of two. On a CPU the split head's
    cost is small matrix products and the calls around them, and the pair takes about 0.7 of the
    time of the two alone, with the same result to float rounding. For inference only: it reads
    the modules' weights, and stacks them again whenever an optimiser has changed them.
    ``(B, d_in) -> (B, d_out_a + d_out_b)``."""

    def __init__(self, a: nn.Sequential, b: nn.Sequential):
        if [type(m) for m in a] != [type(m) for m in b]:
            raise ValueError("paired MLPs must have the same layers")
        self.pairs = [(la, lb) for la, lb in zip(a, b) if not isinstance(la, nn.Dropout)]
        # An optimiser updates parameters in place, which bumps their version counters.
        self._params = [p for la, lb in self.pairs for m in (la, lb) for p in m.parameters()]
        self._version: tuple[int, ...] | None = None
        self._stacked: list[tuple[torch.Tensor, ...] | None] = []

    def _stack(self) -> None:
        version = tuple(p._version for p in self._params)
        if version == self._version:
            return
        self._stacked = []
        for la, lb in self.pairs:
            if isinstance(la, nn.Linear):
                self._stacked.append((torch.stack([la.weight.T, lb.weight.T]).detach().contiguous(),
                                      torch.stack([la.bias, lb.bias])[:, None].detach()))
            elif isinstance(la, nn.LayerNorm):
                self._stacked.append((torch.stack([la.weight, lb.weight])[:, None].detach(),
                                      torch.stack([la.bias, lb.bias])[:, None].detach()))
            else:
                self._stacked.append(None)
        self._version = version

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self._stack()
        h = x.expand(2, *x.shape)
        for (la, _), stacked in zip(self.pairs, self._stacked):
            if isinstance(la, nn.Linear):
                weight, bias = stacked if stacked[0].dtype == h.dtype else (w.to(h.dtype) for w in stacked)
                h = torch.baddbmm(bias, h, weight)
            elif isinstance(la, nn.LayerNorm):
                h = nn.functional.layer_norm(h, la.normalized_shape, eps=la.eps) * stacked[0] + stacked[1]
            elif isinstance(la, nn.ReLU):
                h = torch.relu(h)
            else:
                raise TypeError(f"PairedMLP: no pairing for {type(la).__name__}")
        return torch.cat([h[0], h[1]], dim=-1)


def to_hypothesis_frame(z: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``H̃⁻¹ z`` for latent vectors as points. ``z (B, D, 3)``, ``R (B, 3, 3)``, ``t (B, 3)``."""
    return (z - t[:, None, :]) @ R


def alignment_features(scene: torch.Tensor, obj: torch.Tensor) -> torch.Tensor:
    """Torque-like ``mean_i (o_i − ō) × (s_i − o_i)`` and mean offset ``s̄ − ō`` between
    index-aligned latents: the rotation and translation that would pull ``obj`` onto ``scene``
    (the body-frame gradient of their squared distance). ``(B, D, 3), (B, D, 3) -> (B, 6)``."""
    obj_centre = obj.mean(1, keepdim=True)
    torque = torch.cross(obj - obj_centre, scene - obj, dim=-1).mean(1)
    return torch.cat([torque, scene.mean(1) - obj_centre[:, 0]], dim=-1)


def normalised_shape(z: torch.Tensor) -> torch.Tensor:
    """Latent vectors about their mean, scaled to unit RMS length: the latent's orientation
    pattern without its position or scale. ``(B, D, 3) -> (B, D, 3)``."""
    centred = z - z.mean(1, keepdim=True)
    return centred / centred.pow(2).sum(-1).mean(1).sqrt().clamp_min(1e-8)[:, None, None]


class ScoreNet(nn.Module):
    def __init__(self, config: ScoreNetConfig, latent_vectors: int):
        super().__init__()
        self.config = config
        self.time_embedding = FourierTimeEmbedding(config.time_embed_dim, config.fourier_scale)
        d_in = 6 * latent_vectors + config.time_embed_dim
        d_in += 6 if config.frame == "camera" else 0
        d_in += 6 if config.alignment_features else 0
        if config.heads == "split":
            self.translation_head = mlp(d_in, config, 3)
            self.rotation_head = mlp(d_in, config, 3)
        else:
            self.head = mlp(d_in, config, 6)

    def paired_heads(self) -> PairedMLP | None:
        """The split heads as one :class:`PairedMLP` for inference (``forward(paired=...)``), or
        ``None`` for a single head."""
        return PairedMLP(self.translation_head, self.rotation_head) if self.config.heads == "split" else None

    def forward(
        self, z_s: torch.Tensor, z_o: torch.Tensor, R: torch.Tensor, t: torch.Tensor, time: torch.Tensor,
        noise_std: torch.Tensor, paired: PairedMLP | None = None,
    ) -> torch.Tensor:
        """``z_s, z_o (B, D, 3)``, ``R (B, 3, 3)``, ``t (B, 3)``, ``time (B,)``, ``noise_std (B, 6)``
        (the per-dimension noise std at ``time``) -> raw score ``(B, 6)``. ``paired``: the split
        heads of :meth:`paired_heads`, evaluated as one."""
        if self.config.frame == "hypothesis":
            # The latents' shape (centred, unit RMS) goes in apart from their position: the rotation
            # part then sees inputs that a translation error barely changes.
            scene, obj = to_hypothesis_frame(z_s, R, t), to_hypothesis_frame(z_o, R, t)
            scene_shape, obj_shape = normalised_shape(scene), normalised_shape(obj)
            parts = [scene_shape.flatten(1), obj_shape.flatten(1)]
            if self.config.alignment_features:
                # Torque of the shapes and offset of the positions, each divided by its noise std,
                # which is the scale of the target (−z): the head starts from a near-linear map.
                torque = alignment_features(scene_shape, obj_shape)[:, :3]
                offset = alignment_features(scene, obj)[:, 3:]
                parts += [torque / noise_std[:, 3:], offset / noise_std[:, :3]]
        else:
            parts = [z_s.flatten(1), z_o.flatten(1), se3_log(R, t)]
            if self.config.alignment_features:
                parts.append(alignment_features(z_s, z_o))
        parts.append(self.time_embedding(time))
        features = torch.cat(parts, dim=-1)
        if paired is not None:
            out = paired(features)
        elif self.config.heads == "split":
            out = torch.cat([self.translation_head(features), self.rotation_head(features)], dim=-1)
        else:
            out = self.head(features)
        if self.config.frame == "hypothesis":
            # The head speaks the body frame; the translation score lives in the camera frame.
            out = torch.cat([(R @ out[:, :3, None]).squeeze(-1), out[:, 3:]], dim=-1)
        return out
