"""How well a posed model explains the observed cloud: the truncated fit residual.

The score and the latent distance judge a pose through the network. The residual judges it by
geometry alone: the mean distance from each observed point to the posed model's surface, each
distance capped at ``truncate`` × the object's diameter (0.1, the accuracy threshold), so that
background a bad mask lets in costs every pose the same bounded amount instead of deciding the
ranking. A mug turned so that its handle points away leaves the observed handle unexplained; a
pose that fits it does not. Not part of the paper's method; the ``joint`` ranking rule
(:mod:`model.inference.selection`) weighs it beside the model's two keys.

The surface distance is looked up in a distance field: a grid over the object's bounding box,
grown by the cap, holding each cell's distance to the nearest point of the object cloud. One
lookup per observed point and pose replaces a nearest-neighbour search, on a CPU or a GPU alike.
On a GPU the lookups are torch's ``grid_sample``; on a CPU one loop compiled by numba, which
interpolates the same way in float64 (to 3e-7 of ``grid_sample``) in about a third of its time
there: the second look of a frame's boxes weighs every candidate point of every box against every
box's best poses.

Example:
    >>> pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    >>> field = distance_field(pts, resolution=33)
    >>> round(field.cap, 3)  # 0.1 × the diameter, √2
    0.141
    >>> scene = pts[None] + torch.tensor([0.0, 0.0, 0.05])  # every point 5 cm off the model
    >>> r = residual(field, scene, torch.eye(3)[None], torch.zeros(1, 3))
    >>> bool(abs(r.item() - 0.05) < 0.01)
    True
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

TRUNCATE = 0.1  # diameters; distances beyond it count as this
RESOLUTION = 64  # cells along the longest side of the grid
# False: grid_sample on a CPU too, as a GPU computes it (what tests of the GPU's code paths hold
# a CPU run to: a ranking's near-ties can turn on the last bit).
COMPILED_ON_CPU = True


@dataclass(frozen=True)
class DistanceField:
    """``grid (D, H, W)``: distance to the object cloud, capped, at cell centres ``lo + i × step``
    along z, y, x (grid_sample's order); ``lo (3,)`` and ``hi (3,)`` bound the grid in object
    coordinates (x, y, z); ``cap`` the largest distance it holds, in the points' units."""

    grid: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    cap: float

    def to(self, device: torch.device | str) -> "DistanceField":
        return DistanceField(self.grid.to(device), self.lo.to(device), self.hi.to(device), self.cap)


def diameter(points: torch.Tensor) -> float:
    """Largest distance between two points of the cloud. ``(M, 3) -> float``."""
    return float(torch.cdist(points[None], points[None])[0].max())


def distance_field(points: torch.Tensor, truncate: float = TRUNCATE, resolution: int = RESOLUTION) -> DistanceField:
    """The capped distance field of an object cloud ``points (M, 3)`` (object coordinates); the
    cap is ``truncate`` × the cloud's diameter."""
    cap = truncate * diameter(points)
    lo = points.min(0).values - cap
    hi = points.max(0).values + cap
    step = float((hi - lo).max()) / (resolution - 1)
    axes = [np.linspace(float(lo[i]), float(hi[i]), max(2, int(np.ceil(float(hi[i] - lo[i]) / step)) + 1))
            for i in range(3)]
    hi = torch.tensor([a[-1] for a in axes], dtype=points.dtype)
    x, y, z = np.meshgrid(*axes, indexing="ij")
    cells = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    dist, _ = cKDTree(points.detach().cpu().numpy()).query(cells, workers=-1)
    grid = torch.as_tensor(np.minimum(dist, cap).reshape(x.shape), dtype=points.dtype)
    return DistanceField(grid.permute(2, 1, 0).contiguous(), lo.to(points.dtype), hi, cap)


def residual(field: DistanceField, scene: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Mean capped distance from the observed points to the model posed by ``(R, t)``, for each
    pose: ``scene (P, N, 3)`` or ``(N, 3)`` shared, ``R (P, 3, 3)``, ``t (P, 3)`` -> ``(P,)``, in
    the field's units."""
    return surface_distances(field, scene, R, t).mean(dim=1)


def residuals_by_run(fields: list[DistanceField], scenes: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                     counts: list[int]) -> list[torch.Tensor]:
    """Each request's :func:`residual` ``(P_g,)`` at the poses ``R (P, 3, 3), t (P, 3)``, the
    requests' particles lying one after another in runs of ``counts``: ``scenes (G, N, 3)`` and
    ``fields`` one a request, in the same order."""
    return [residual(field, scenes[g], R_g, t_g) if len(R_g) else R_g.new_zeros(0)
            for g, (field, R_g, t_g) in enumerate(zip(fields, R.split(counts), t.split(counts)))]


def surface_distances(field: DistanceField, scene: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Each observed point's capped distance to the model posed by ``(R, t)``: ``scene (P, N, 3)``
    or ``(N, 3)`` shared, ``R (P, 3, 3)``, ``t (P, 3)`` -> ``(P, N)``, in the field's units. A point
    outside the grid is farther than the cap from the model."""
    if COMPILED_ON_CPU and scene.device.type == "cpu" and not (scene.requires_grad or R.requires_grad
                                                               or t.requires_grad):
        scenes = scene[None] if scene.dim() == 2 else scene
        out = _sampled(field.grid.numpy(), field.lo.double().numpy(), field.hi.double().numpy(), field.cap,
                       scenes.numpy(), R.numpy(), t.numpy())
        return torch.from_numpy(out).to(scene.dtype)
    return grid_sampled(field, scene, R, t)


def grid_sampled(field: DistanceField, scene: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """:func:`surface_distances` by torch's ``grid_sample``: a GPU's way, and a gradient's."""
    local = torch.einsum("pij,pnj->pni", R.transpose(1, 2), scene.expand(len(R), -1, -1) - t[:, None])
    coords = 2.0 * (local - field.lo) / (field.hi - field.lo) - 1.0  # grid_sample's [-1, 1], x first
    volume = field.grid[None, None].to(scene.dtype)
    sampled = F.grid_sample(volume, coords.reshape(1, 1, 1, -1, 3), mode="bilinear", padding_mode="border",
                            align_corners=True).reshape(len(R), -1)
    outside = (coords.abs() > 1.0).any(dim=-1)
    return torch.where(outside, torch.full_like(sampled, field.cap), sampled)


@numba.njit(cache=True)
def _sampled(grid, lo, hi, cap, scenes, R, t):
    """:func:`surface_distances` as one loop: ``grid (D, H, W)``, ``lo, hi (3,)``, ``scenes (1 or P,
    N, 3)``, ``R (P, 3, 3)``, ``t (P, 3)`` -> ``(P, N)`` float64. Trilinear between the cells as
    ``grid_sample`` with ``align_corners=True``."""
    P, N = R.shape[0], scenes.shape[1]
    cells = np.array([grid.shape[2], grid.shape[1], grid.shape[0]])  # along x, y, z
    out = np.empty((P, N))
    at = np.empty(3)
    for p in range(P):
        s = scenes[0 if scenes.shape[0] == 1 else p]
        for n in range(N):
            d0, d1, d2 = s[n, 0] - t[p, 0], s[n, 1] - t[p, 1], s[n, 2] - t[p, 2]
            inside = True
            for a in range(3):  # R^T (s - t) along axis a, as a fraction of the grid's extent
                f = ((R[p, 0, a] * d0 + R[p, 1, a] * d1 + R[p, 2, a] * d2) - lo[a]) / (hi[a] - lo[a])
                inside &= 0.0 <= f <= 1.0
                at[a] = f * (cells[a] - 1)
            if not inside:
                out[p, n] = cap
                continue
            x, y, z = min(int(at[0]), cells[0] - 2), min(int(at[1]), cells[1] - 2), min(int(at[2]), cells[2] - 2)
            wx, wy, wz = at[0] - x, at[1] - y, at[2] - z
            total = 0.0
            for dz in range(2):
                for dy in range(2):
                    row = grid[z + dz, y + dy]
                    weight = (wz if dz else 1.0 - wz) * (wy if dy else 1.0 - wy)
                    total += weight * ((1.0 - wx) * row[x] + wx * row[x + 1])
            out[p, n] = total
    return out
