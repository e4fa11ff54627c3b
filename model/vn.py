"""Vector-neuron layers (Deng et al. 2021) in a channel-last layout.

A VN feature is a set of C 3-vectors stored as ``(..., 3, C)``: the xyz axis second to last and
the channel axis last, so every linear map is a plain matmul over C. No layer ever mixes the xyz
axis, hence each commutes with rotations: ``f(R x) = R f(x)`` where ``R`` acts on the xyz axis.

Example:
    >>> layer = VNLinearReLU(4, 8)
    >>> x = torch.randn(2, 3, 4)
    >>> R = torch.linalg.qr(torch.randn(3, 3))[0]
    >>> torch.allclose(layer(R @ x), R @ layer(x), atol=1e-5)
    True
"""
from __future__ import annotations

import torch
from torch import nn

_EPS = 1e-6


class VNLinear(nn.Module):
    """Bias-free channel mixing ``(..., 3, C_in) -> (..., 3, C_out)``."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.map = nn.Linear(c_in, c_out, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.map(x)


def vn_relu(x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Keep each vector of ``x`` where it points along its direction ``d``; otherwise remove its
    component along ``d``. ``x, d (..., 3, C) -> (..., 3, C)``."""
    dot = (x * d).sum(-2, keepdim=True)
    d_norm2 = (d * d).sum(-2, keepdim=True)
    # x − min(dot, 0)/|d|² · d in one fused pass: where dot ≥ 0 it leaves x as it is, and no
    # second full-size tensor is built to choose from (2.6× faster than a where on the CPU).
    return torch.addcmul(x, dot.clamp(max=0) / (d_norm2 + _EPS), d, value=-1)


class VNReLU(nn.Module):
    """VN-ReLU with a learned direction per channel ``(..., 3, C) -> (..., 3, C)``."""

    def __init__(self, channels: int):
        super().__init__()
        self.direction = nn.Linear(channels, channels, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return vn_relu(x, self.direction(x))


class VNLinearReLU(nn.Module):
    """VN linear map followed by VN-ReLU whose direction is computed from the *input*."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.map = nn.Linear(c_in, c_out, bias=False)
        self.direction = nn.Linear(c_in, c_out, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return vn_relu(self.map(x), self.direction(x))

    def mean_over_neighbours(self, x: torch.Tensor) -> torch.Tensor:
        """``forward(x).mean(-3)`` without forming ``forward(x)``: ``(..., k, 3, C_in) -> (..., 3, C_out)``.

        Each output channel's ``d·x'`` and ``|d|²`` are quadratic forms of the input's own Gram
        matrix ``xᵀx`` (C_in × C_in), and given the VN-ReLU's coefficient the output is linear in
        the input, so the mean over the k neighbours moves inside. Only ``(..., k, C_out)``
        coefficients are formed, where ``forward`` forms two ``(..., k, 3, C_out)`` tensors and the
        ReLU as many again: for the encoder's stem (C_in = 3, C_out = 32, k = 16) 1.2 against
        2.4-7 ms a cloud of 512 points on 2 CPU cores (docs/history/2026-12-22.md). Equal to
        ``forward(x).mean(-3)`` up to float rounding.

        Example:
            >>> layer = VNLinearReLU(3, 8)
            >>> x = torch.randn(2, 10, 4, 3, 3)
            >>> torch.allclose(layer.mean_over_neighbours(x), layer(x).mean(-3), atol=1e-6)
            True
        """
        *lead, k, _, c_in = x.shape
        w, d = self.map.weight, self.direction.weight  # (C_out, C_in)
        c_out = w.shape[0]
        flat = x.reshape(-1, k, 3, c_in)
        gram = (flat.transpose(-1, -2) @ flat).reshape(-1, k, c_in * c_in)
        # (C_in², 2 C_out): the quadratic forms W_ci D_cj (the dot) and D_ci D_cj (|d|²)
        forms = torch.cat([w[:, :, None] * d[:, None, :], d[:, :, None] * d[:, None, :]]).reshape(2 * c_out, -1).T
        dot, d_norm2 = (gram @ forms).split(c_out, dim=-1)
        coefficient = dot.clamp(max=0) / (d_norm2 + _EPS)  # (M, k, C_out), vn_relu's
        # Σ_k coefficient_kc x_k, then each channel's direction row: Σ_k coefficient_kc (x_k Dᵀ)_c
        weighted = torch.bmm(coefficient.transpose(1, 2), flat.transpose(-1, -2).reshape(-1, k, c_in * 3))
        correction = (d.view(1, c_out, 1, c_in) @ weighted.view(-1, c_out, c_in, 3)).squeeze(-2)  # (M, C_out, 3)
        out = flat.mean(1) @ w.T - correction.transpose(1, 2) / k
        return out.reshape(*lead, 3, c_out)


class VNResnetBlock(nn.Module):
    """``x + fc1(relu(fc0(relu(x))))`` with a linear shortcut when the width changes.
    ``(..., 3, C_in) -> (..., 3, C_out)``. ``fc1`` starts at zero so each block starts as identity."""

    def __init__(self, c_in: int, c_out: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or min(c_in, c_out)
        self.relu0 = VNReLU(c_in)
        self.fc0 = VNLinear(c_in, hidden)
        self.relu1 = VNReLU(hidden)
        self.fc1 = VNLinear(hidden, c_out)
        nn.init.zeros_(self.fc1.map.weight)
        self.shortcut = VNLinear(c_in, c_out) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx = self.fc1(self.relu1(self.fc0(self.relu0(x))))
        return self.shortcut(x) + dx


class VNMaxPool(nn.Module):
    """Per channel, the vector with the largest projection on a learned direction.
    ``(B, N, 3, C) -> (B, 3, C)``: pools over the point axis N."""

    def __init__(self, channels: int):
        super().__init__()
        self.direction = nn.Linear(channels, channels, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dot = (x * self.direction(x)).sum(-2)  # (B, N, C)
        index = dot.argmax(dim=1)  # (B, C)
        index = index[:, None, None, :].expand(-1, 1, 3, -1)
        return torch.gather(x, 1, index).squeeze(1)
