"""Nearest camera-facing model points by lookup: the correspondences of ICP (:mod:`model.inference.refine`).

ICP pairs each observed point with the nearest model point that faces the camera at the current
pose. A search for it compares every observed point with every model point of every particle,
which on two CPU cores cost more than the whole Langevin run. Here that search is done once per
object, ahead of time: for each of 14 viewing directions (the cube's 6 faces and 8 corners), a grid
over the object's box, grown by a margin, holds in each cell the index of the nearest cloud point
that can face a camera seen in about that direction. A pose reads its matches from the grid of the
direction nearest its own view of the object, one gather per observed point, on a CPU or a GPU
alike. A grid keeps
every point that faces some view nearer its direction than any other, so a point the camera sees
is never left out; a matched point the camera does not see at the pose is dropped by ICP's step
(:func:`~model.inference.refine.icp_step`).

Example:
    >>> points = torch.tensor([[0.0, 0, 0], [0.0, 0, 1]])      # a thin plate's two sides, 1 apart
    >>> normals = torch.tensor([[0.0, 0, -1], [0.0, 0, 1]])    # facing -z and +z
    >>> pack = FieldPack.of([nearest_field(points, normals, resolution=17)])
    >>> seen_from = torch.tensor([[0.0, 0, -1], [0.0, 0, 1]])  # the camera below, then above
    >>> view = view_index(seen_from)
    >>> near_bottom = torch.tensor([[[0.0, 0, 0.2]], [[0.0, 0, 0.2]]])
    >>> nearest_points(pack, torch.zeros(2, dtype=torch.long), view, near_bottom).tolist()
    [[0], [1]]
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

MARGIN = 0.25  # diameters the grid reaches beyond the object's box, so a pose a few cm off still reads it
RESOLUTION = 64  # cells along the longest side of the grid
# The cube's 6 face and 8 corner directions: every viewing direction is within 36.2° of one.
VIEWS = torch.nn.functional.normalize(torch.tensor(
    [v for v in itertools.product((-1.0, 0.0, 1.0), repeat=3) if sum(map(abs, v)) in (1.0, 3.0)]), dim=-1)
# A direction's grid holds every point that faces some view nearer it than any other direction:
# n·v > −sin 36.2°. Leaving out a point the camera sees would pair its observed points with the
# wrong surface; a point kept that the camera does not see only loses its pairs (icp_step drops them).
REACH = float(np.sin(np.radians(36.2)))


@dataclass(frozen=True)
class NearestField:
    """``index (V, D, H, W)`` int: for each of :data:`VIEWS` and each cell centre ``lo + i × step``
    (z, y, x order), the cloud point nearest it among those that can face that view
    (:data:`REACH`); ``lo, hi (3,)`` bound the grid in object coordinates (x, y, z)."""

    index: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    def to(self, device: torch.device | str) -> "NearestField":
        return NearestField(self.index.to(device), self.lo.to(device), self.hi.to(device))


def nearest_field(points: torch.Tensor, normals: torch.Tensor, margin: float = MARGIN,
                  resolution: int = RESOLUTION) -> NearestField:
    """The nearest-facing-point grids of an object cloud ``points, normals (M, 3)``, object
    coordinates; the grid reaches ``margin`` × the cloud's extent beyond its box."""
    pts = points.detach().cpu().double().numpy()
    nrm = normals.detach().cpu().double().numpy()
    pad = margin * float(np.linalg.norm(pts.max(0) - pts.min(0)))
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    cells_along = np.maximum(2, np.ceil((hi - lo) / (hi - lo).max() * (resolution - 1)).astype(int) + 1)
    axes = [np.linspace(lo[i], hi[i], cells_along[i]) for i in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")  # (D, H, W) = cells along z, y, x
    cells = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    dtype = torch.int16 if len(pts) <= torch.iinfo(torch.int16).max else torch.int32
    grids = []
    for view in VIEWS.double().numpy():
        facing = np.flatnonzero(nrm @ view > -REACH)
        if len(facing) == 0:  # a cloud with no point facing this way (an open sheet): its nearest of all
            facing = np.arange(len(pts))
        _, nearest = cKDTree(pts[facing]).query(cells, workers=-1)
        grids.append(torch.as_tensor(facing[nearest].reshape(z.shape), dtype=dtype))
    return NearestField(torch.stack(grids), torch.as_tensor(lo, dtype=points.dtype),
                        torch.as_tensor(hi, dtype=points.dtype))


@dataclass(frozen=True)
class FieldPack:
    """Several objects' fields in one flat tensor, so that the particles of a batch read their
    matches in one gather whatever object each poses. ``index (C,)`` the fields one after another,
    each flattened in its (V, D, H, W) order; ``offset (G,)`` long where each begins; ``size (G, 3)``
    long its cells along x, y, z; ``lo, hi (G, 3)`` its bounds."""

    index: torch.Tensor
    offset: torch.Tensor
    size: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    @classmethod
    def of(cls, fields: list[NearestField]) -> "FieldPack":
        device = fields[0].index.device
        counts = torch.tensor([f.index.numel() for f in fields])
        dtype = torch.int32 if any(f.index.dtype == torch.int32 for f in fields) else torch.int16
        return cls(torch.cat([f.index.reshape(-1).to(dtype) for f in fields]), (torch.cumsum(counts, 0) - counts).to(device),
                   torch.tensor([f.index.shape[:0:-1] for f in fields], dtype=torch.long, device=device),
                   torch.stack([f.lo for f in fields]), torch.stack([f.hi for f in fields]))


def view_index(toward_camera: torch.Tensor) -> torch.Tensor:
    """Which of :data:`VIEWS` is nearest each direction ``toward_camera (P, 3)`` (object frame, any
    length). ``-> (P,)`` long."""
    return (toward_camera @ VIEWS.to(toward_camera).T).argmax(-1)


def nearest_points(pack: FieldPack, which: torch.Tensor, view: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """The index of the cloud point nearest each point ``local (P, N, 3)`` among those that can
    face ``view (P,)`` long (:func:`view_index`), in the object ``which (P,)`` long of the pack, object
    coordinates, read from the grid cell the point falls in. A point outside the grid reads its
    nearest border cell. ``-> (P, N)`` long."""
    lo, hi, size = pack.lo[which][:, None], pack.hi[which][:, None], pack.size[which][:, None]
    cell = ((local - lo) / (hi - lo) * (size - 1)).round().long()
    cell = torch.minimum(cell.clamp_min(0), size - 1)
    base = pack.offset[which] + view * size[:, 0].prod(-1)
    flat = base[:, None] + (cell[..., 2] * size[..., 1] + cell[..., 1]) * size[..., 0] + cell[..., 0]
    return pack.index[flat].long()
