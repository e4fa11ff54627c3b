"""What the estimator prepares once per object cloud, and keeps for every request of it.

A request's object cloud (metres, its own frame) is subsampled to ``cloud.object_points`` in a
fixed shuffled order and scaled to network units (:class:`ObjectSamples`); from those samples
the estimator builds, the first time it meets the object, the distance field of the fit residual
(:mod:`model.inference.residual`), the nearest-point field ICP reads its matches from
(:mod:`model.inference.nearest`) and, with a latent cache, the object's latent table
(:mod:`model.inference.latent_cache`). They are kept by the cloud's bytes (:func:`cloud_memo`).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from model.inference.latent_cache import LatentCacheConfig, LatentTable, build_table, encoder_digest, load_or_build, table_key
from model.inference.nearest import NearestField, nearest_field
from model.inference.residual import DistanceField, distance_field
from model.inference.types import ObjectCloud
from model.network.config import CloudConfig


@dataclass(frozen=True)
class ObjectSamples:
    """An object cloud as the stages read it: ``points, normals (M, 3)``, network units, object
    frame, on the estimator's device; ``memo`` its :func:`cloud_memo`, ``source`` its
    ``ObjectCloud.source``; ``twins (S, 4, 4)`` its shape's near-symmetries that are not declared
    symmetries (``ModeShape.twins``), network units."""

    points: torch.Tensor
    normals: torch.Tensor
    memo: bytes
    source: str
    twins: torch.Tensor


def cloud_memo(obj: ObjectCloud) -> bytes:
    """The in-memory key of an object's table and fields: its cloud's bytes, read from the host
    arrays, so that a request on a GPU copies nothing back to find them."""
    return np.ascontiguousarray(obj.points).tobytes() + np.ascontiguousarray(obj.normals).tobytes()


def padded_clouds(objects: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Object clouds of several sizes ``[(points (M_g, 3), normals (M_g, 3))]`` as one batch: each
    cycled through its own points up to the largest size. ``-> points, normals (G, M, 3)`` and
    ``valid (G, M)``, True on each cloud's first pass. A cycled cloud's first ``k`` points are its
    own first ``k`` (where ``k ≤ M_g``), and its nearest points are its own."""
    size = max(len(p) for p, _ in objects)
    slots = torch.arange(size, device=objects[0][0].device)
    index = [slots % len(p) for p, _ in objects]
    return (torch.stack([p[i] for (p, _), i in zip(objects, index)]),
            torch.stack([n[i] for (_, n), i in zip(objects, index)]),
            torch.stack([slots < len(p) for p, _ in objects]))


class ObjectStore:
    """The samples of each object cloud, and its fields and latent table, each built once.

    Args:
        model: the score model whose encoder the tables are keyed by.
        cloud: the model's cloud sizes and unit.
        device: where the samples, fields and tables live.
        encode: the estimator's object encoder, ``(B, N, 3) -> (B, D, 3)``, that builds a table.
        bf16: whether ``encode`` runs under bf16 autocast (a table's key says so).
        latent_cache: where tables are kept on disk; ``None``: no tables.
    """

    def __init__(self, model: torch.nn.Module, cloud: CloudConfig, device: torch.device,
                 encode: Callable[[torch.Tensor], torch.Tensor], bf16: bool, latent_cache: LatentCacheConfig | None):
        self.model = model
        self.cloud = cloud
        self.device = device
        self.encode = encode
        self.bf16 = bf16
        self.latent_cache = latent_cache
        self.tables: dict[bytes, LatentTable] = {}  # cloud_memo -> the object's table
        self.fields: dict[bytes, DistanceField] = {}  # cloud_memo -> its distance field
        self.nearest_fields: dict[bytes, NearestField] = {}  # cloud_memo -> its ICP matches
        self._encoder_hash: str | None = None

    def with_latent_cache(self, config: LatentCacheConfig | None) -> "ObjectStore":
        """A store of the same fields, its tables under another latent-cache setting (none yet)."""
        other = ObjectStore(self.model, self.cloud, self.device, self.encode, self.bf16, config)
        other.fields, other.nearest_fields, other._encoder_hash = self.fields, self.nearest_fields, self._encoder_hash
        return other

    def samples(self, obj: ObjectCloud) -> ObjectSamples:
        """The network-unit object cloud, subsampled to ``cloud.object_points`` in a fixed shuffled
        order (so the render's choice of visible points is the same for every request)."""
        points = torch.as_tensor(obj.points, dtype=torch.float32) / self.cloud.unit_m
        normals = torch.as_tensor(obj.normals, dtype=torch.float32)
        order = torch.randperm(len(points), generator=torch.Generator().manual_seed(0))
        order = order[: self.cloud.object_points]
        twins = torch.tensor(obj.shape.twins if obj.shape is not None else np.zeros((0, 4, 4)), dtype=torch.float32)
        twins[:, :3, 3] /= self.cloud.unit_m  # a copy: the shape's own array stays in metres
        return ObjectSamples(points[order].to(self.device), normals[order].to(self.device), cloud_memo(obj), obj.source,
                             twins.to(self.device))

    def field(self, s: ObjectSamples) -> DistanceField:
        """The object's distance field (:mod:`model.inference.residual`)."""
        if s.memo not in self.fields:
            self.fields[s.memo] = distance_field(s.points.cpu()).to(s.points.device)
        return self.fields[s.memo]

    def nearest(self, s: ObjectSamples) -> NearestField:
        """The object's nearest-facing-point field (:mod:`model.inference.nearest`), where ICP reads
        its matches."""
        if s.memo not in self.nearest_fields:
            self.nearest_fields[s.memo] = nearest_field(s.points.cpu(), s.normals.cpu()).to(s.points.device)
        return self.nearest_fields[s.memo]

    def table(self, s: ObjectSamples) -> LatentTable:
        """The object's latent table: from memory, from the disk cache, or encoded now (about
        ``directions`` encoder passes)."""
        if self.latent_cache is None:
            raise RuntimeError("prepare: this estimator has no latent cache configured")
        if s.memo not in self.tables:
            self.tables[s.memo] = load_or_build(
                self.table_key(s), lambda: build_table(s.points, s.normals, self.encode, self.cloud.points,
                                                       self.cloud.unit_m, self.latent_cache), self.latent_cache,
                s.points.device)  # the tensors' own device ('cuda:0', not 'cuda'): one grid per device
        return self.tables[s.memo]

    def table_key(self, s: ObjectSamples) -> str:
        """The cache key of the object's table under the encoder's weights and the cache settings."""
        if self._encoder_hash is None:
            self._encoder_hash = encoder_digest(self.model)
        return table_key(self._encoder_hash, s.points, s.normals, self.latent_cache, self.bf16, s.source)
