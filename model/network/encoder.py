"""The VN point-cloud encoder and its SE(3)-equivariant latent (docs/design.md#the-model).

``VNEncoder`` maps a cloud ``(B, N, 3)`` to D latent vectors ``(B, D, 3)``, exactly
SO(3)-equivariant about the origin. :func:`equivariant_latent` adds the centring trick,
``z = P(X − x̄) + x̄``, which makes the latent SE(3)-equivariant: ``z(X Rᵀ + t) = z(X) Rᵀ + t``.

Example:
    >>> enc = VNEncoder(EncoderConfig(knn=4, stem_channels=4, hidden=8, blocks=1, latent_vectors=5))
    >>> equivariant_latent(enc, torch.randn(2, 32, 3)).shape
    torch.Size([2, 5, 3])
"""
from __future__ import annotations

import torch
from torch import nn

from model.network.config import EncoderConfig
from model.vn import VNLinear, VNLinearReLU, VNMaxPool, VNReLU, VNResnetBlock


def knn_indices(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, itself included. ``(B, N, 3) -> (B, N, k)``."""
    distances = torch.cdist(points, points)
    return distances.topk(k, dim=-1, largest=False).indices


def edge_features(points: torch.Tensor, k: int) -> torch.Tensor:
    """Edge vectors ``(x_j − x_i, x_i, x_j × x_i)`` over the k neighbours j of each point i.
    ``(B, N, 3) -> (B, N, k, 3, 3)``, channels last. Rotation-equivariant about the origin only:
    ``x_i`` and the cross product depend on where the origin is, hence the centring trick."""
    index = knn_indices(points, min(k, points.shape[1]))
    batch = torch.arange(points.shape[0], device=points.device)[:, None, None]
    neighbours = points[batch, index]  # (B, N, k, 3)
    centre = points[:, :, None, :].expand_as(neighbours)
    cross = torch.cross(neighbours, centre, dim=-1)
    return torch.stack([neighbours - centre, centre, cross], dim=-1)


class VNEncoder(nn.Module):
    """Edge-conv stem, VN ResNet blocks with a pooled global feature, pooling, VN linear to D."""

    def __init__(self, config: EncoderConfig):
        super().__init__()
        self.config = config
        h = config.hidden
        self.stem = VNLinearReLU(3, config.stem_channels)
        self.lift = VNLinear(config.stem_channels, 2 * h)
        self.blocks = nn.ModuleList(VNResnetBlock(2 * h, h) for _ in range(config.blocks))
        self.pool = VNMaxPool(h) if config.pooling == "max" else None
        self.out_relu = VNReLU(h)
        self.out = VNLinear(h, config.latent_vectors)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``points (B, N, 3) -> latent (B, D, 3)``."""
        x = self.stem.mean_over_neighbours(edge_features(points, self.config.knn))  # (B, N, 3, stem)
        x = self.lift(x)
        for i, block in enumerate(self.blocks):
            x = block(x)  # (B, N, 3, h)
            if i < len(self.blocks) - 1:
                # Every point sees the whole cloud: its own feature next to the cloud's mean.
                x = torch.cat([x, x.mean(dim=1, keepdim=True).expand_as(x)], dim=-1)
        pooled = self.pool(x) if self.pool is not None else x.mean(dim=1)  # (B, 3, h)
        return self.out(self.out_relu(pooled)).transpose(-1, -2)


def equivariant_latent(encoder: nn.Module, points: torch.Tensor) -> torch.Tensor:
    """``z = P(X − x̄) + x̄``: SE(3)-equivariant latent. ``(B, N, 3) -> (B, D, 3)``."""
    centroid = points.mean(dim=1, keepdim=True)
    return encoder(points - centroid) + centroid
