"""Partial rendering: the part of an object cloud that faces the camera under a pose.

The object is a set of surface points with outward normals in its own frame. Under a pose
``(R, t)`` a point ``p`` with normal ``n`` is kept when it faces the camera,
``(p − c)·n / ‖p − c‖ ≤ −ε``, the camera centre ``c`` sitting wherever the caller's frame puts it
(the origin of the camera frame; ``−x̄`` in a frame centred on the scene mean ``x̄``). This is the
paper's perspective test; self-occlusion is not modelled. ``ε`` is 0 at inference and noisy,
per sample, during training (docs/design.md#partial-rendering).

Example:
    >>> pts = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])  # two poles of a unit sphere
    >>> R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 5.0]])
    >>> partial_render(pts, pts, R, t, n_out=2)[0]  # only the pole facing the camera, repeated
    tensor([[0., 0., 4.],
            [0., 0., 4.]])
"""
from __future__ import annotations

import torch

from model.se3 import transform_points


def facing_cosine(
    points: torch.Tensor, normals: torch.Tensor, R: torch.Tensor, t: torch.Tensor, camera: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed points and the cosine between each viewing ray and its normal.

    ``points, normals (M, 3)``, ``R (B, 3, 3)``, ``t (B, 3)``, ``camera (B, 3)`` or ``None`` for the
    origin. Returns ``posed (B, M, 3)`` and ``cos (B, M)``; ``cos < 0`` faces the camera.
    """
    posed = transform_points(R, t, points)
    posed_normals = normals @ R.transpose(-1, -2)
    rays = posed if camera is None else posed - camera[:, None, :]
    cos = (rays * posed_normals).sum(-1) / rays.norm(dim=-1).clamp_min(1e-12)
    return posed, cos


def partial_render(
    points: torch.Tensor,
    normals: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    n_out: int,
    camera: torch.Tensor | None = None,
    threshold: torch.Tensor | float = 0.0,
    keys: torch.Tensor | None = None,
) -> torch.Tensor:
    """Camera-facing points of the posed object, resampled to a fixed count.

    Args:
        points, normals: ``(M, 3)`` object cloud and unit outward normals, object frame.
        R, t: ``(B, 3, 3)``, ``(B, 3)`` poses, object -> caller's frame.
        n_out: points per render.
        camera: ``(B, 3)`` camera centre in the caller's frame; ``None`` for the origin.
        threshold: ``ε``, scalar or ``(B,)``: a point is kept when ``cos ≤ −ε``.
        keys: ``(B, M)`` sort keys choosing which visible points to keep. ``None`` keeps them in
            cloud order, so the same visible set always yields the same render; training passes
            random keys.

    Returns:
        ``(B, n_out, 3)``. Fewer than ``n_out`` visible points are cycled; where none passes the
        test, the single most camera-facing point stands for the render.
    """
    posed, cos = facing_cosine(points, normals, R, t, camera)
    threshold = torch.as_tensor(threshold, dtype=cos.dtype, device=cos.device)
    visible = cos <= -threshold.reshape(-1, 1)
    count = visible.sum(1)
    if (count == 0).any():
        most_facing = torch.zeros_like(visible).scatter_(1, cos.argmin(1, keepdim=True), True)
        visible = torch.where((count == 0)[:, None], most_facing, visible)
        count = visible.sum(1)
    if keys is None:
        keys = torch.arange(points.shape[0], device=points.device, dtype=cos.dtype).expand_as(cos)
    order = torch.where(visible, keys, torch.full_like(keys, float("inf"))).argsort(dim=1)
    slot = torch.arange(n_out, device=points.device)[None, :] % count[:, None]
    chosen = torch.gather(order, 1, slot)
    return torch.gather(posed, 1, chosen[..., None].expand(-1, -1, 3))


def training_threshold(batch: int, std: float, clip: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-sample front-facing threshold noise ``ε ~ N(0, std)`` clipped to ``±clip``. ``-> (B,)``."""
    return (torch.randn(batch, generator=generator) * std).clamp(-clip, clip)
