"""Object-frame latent tables: k = 1 fidelity with no object encoding during the Langevin steps.

The encoder is SE(3)-equivariant, so the latent of the object rendered at pose ``H = (R, t)`` is
``z_o(H) = R·L(d) + t``, where ``L(d)`` is the latent, in the object frame, of the points visible
from the viewing direction ``d`` (the unit vector from the object's origin towards the camera,
object frame). The visible set depends on ``d`` alone for a distant camera (docs/design.md#the-latent-cache), so ``L``
is encoded once per object on a dense set of directions and looked up at every step.

A table is tied to the exact weights and object cloud it was encoded from: :func:`table_key`
hashes both (and every setting that changes the latents), and the on-disk cache is keyed by it.

Example:
    >>> d = fibonacci_sphere(100)
    >>> d.shape, bool(torch.allclose(d.norm(dim=1), torch.ones(100)))
    (torch.Size([100, 3]), True)
"""
from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from model.inference.render import partial_render
from model.network.checkpoint import tables_beside
from model.se3 import transform_points

log = logging.getLogger(__name__)
# 2: the file holds the latents only; directions are derived from the size. 3: a cloud with a
# source (a mesh digest) is keyed by it, not by its samples' bytes.
FORMAT_VERSION = 3
# Directions rendered and encoded between two progress reports: a multiple of every encoder batch
# in use (8, 64), so that the encoder meets the same batches as in one pass over all directions.
CHUNK = 256
# What the progress lines call the table being built ("obj 3"); see table_label.
_label: ContextVar[str] = ContextVar("latent_table_label", default="")


@dataclass(frozen=True)
class LatentCacheConfig:
    """``directions``: table size (2562 ≈ 4.5° spacing). ``distance_m``: the camera distance the
    table is rendered from (the middle of Linemod's 0.6–1.1 m). ``neighbours``: directions blended
    per lookup, weighted by inverse angle (1 = nearest). ``cache_dir``: where tables persist
    between runs; ``None`` keeps them in memory only."""

    directions: int = 2562
    distance_m: float = 0.85
    neighbours: int = 3
    cache_dir: Path | None = None
    # Searched after cache_dir and never written: tables shipped beside a checkpoint.
    read_only_dirs: tuple[Path, ...] = ()

    def __post_init__(self):
        if self.directions < 4:
            raise ValueError(f"latent cache directions must be ≥ 4, got {self.directions}")
        if self.distance_m <= 0:
            raise ValueError(f"latent cache distance_m must be > 0, got {self.distance_m}")
        if not 1 <= self.neighbours <= self.directions:
            raise ValueError(f"latent cache neighbours must be in [1, directions], got {self.neighbours}")


def fibonacci_sphere(n: int) -> torch.Tensor:
    """``n`` near-uniform unit vectors (golden-angle spiral). ``-> (n, 3)`` float32."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = torch.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1).float()


class DirectionGrid:
    """Nearest table directions by a cube map: each of ``6·cells²`` cells keeps the ``candidates``
    table directions nearest its centre, so a lookup compares a direction with those only, not
    with the whole table (a ``topk`` over thousands of directions per particle per step was the
    cached sampler's largest cost). With the default sizes every 3-nearest set is among the
    candidates (a test checks this on random directions).

    ``directions (n, 3)`` unit vectors.
    """

    def __init__(self, directions: torch.Tensor, candidates: int = 16):
        self.directions = directions
        # A cell a little smaller than the spacing between directions (~ the table's mean spacing
        # over a cube face of (π/2)² sr), so that 16 candidates cover every 3-nearest set.
        self.cells = cells = max(4, math.ceil(1.2 * math.sqrt(len(directions) / 6)))
        u = (torch.arange(cells, dtype=directions.dtype, device=directions.device) + 0.5) / cells * 2 - 1
        uu, vv = torch.meshgrid(u, u, indexing="ij")
        centres = []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                c = torch.empty(cells, cells, 3, dtype=directions.dtype, device=directions.device)
                c[..., axis] = sign
                c[..., _OTHER_AXES[axis][0]], c[..., _OTHER_AXES[axis][1]] = uu, vv
                centres.append(c.reshape(-1, 3))
        centres = torch.nn.functional.normalize(torch.cat(centres), dim=1)
        self.candidates = (centres @ directions.T).topk(min(candidates, len(directions)), dim=1).indices

    def cell(self, d: torch.Tensor) -> torch.Tensor:
        """Cube-map cell of unit vectors ``d (P, 3) -> (P,)`` long."""
        major, axis = d.abs().max(dim=1)
        sign = (d.gather(1, axis[:, None])[:, 0] > 0).long()
        others = _OTHER_AXES_T.to(d.device)[axis]  # (P, 2)
        uv = d.gather(1, others) / major.clamp_min(1e-12)[:, None]
        iuv = ((uv + 1) / 2 * self.cells).long().clamp(0, self.cells - 1)
        return ((axis * 2 + sign) * self.cells + iuv[:, 0]) * self.cells + iuv[:, 1]

    def nearest(self, d: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` nearest table directions of ``d (P, 3)``: ``index (P, k)`` and ``cos (P, k)``."""
        cand = self.candidates[self.cell(d)]  # (P, C)
        cos = (self.directions[cand] * d[:, None, :]).sum(-1)
        top, j = cos.topk(k, dim=1)
        return cand.gather(1, j), top


_OTHER_AXES = ((1, 2), (0, 2), (0, 1))
_OTHER_AXES_T = torch.tensor(_OTHER_AXES)


@functools.lru_cache(maxsize=None)
def direction_grid(n: int, device: torch.device) -> DirectionGrid:
    """The grid of the ``n`` Fibonacci directions on ``device``, one shared by every table of that
    size, so that a batch's tables share one nearest-direction search."""
    return DirectionGrid(fibonacci_sphere(n).to(device))


class LatentTable:
    """``latents (n, D, 3)`` (object frame, network units) at the directions of ``grid``; a lookup
    blends the ``neighbours`` nearest directions by inverse angle."""

    def __init__(self, grid: DirectionGrid, latents: torch.Tensor, neighbours: int):
        if len(latents) != len(grid.directions):
            raise ValueError(f"latent table: {len(latents)} latents for {len(grid.directions)} directions")
        self.grid, self.latents, self.neighbours = grid, latents, neighbours

    @property
    def directions(self) -> torch.Tensor:
        return self.grid.directions

    def blend(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows and weights for unit directions ``d (P, 3)``: ``index, weight (P, k)``."""
        return blend(self.grid, self.neighbours, d)

    def lookup(self, d: torch.Tensor) -> torch.Tensor:
        """Object-frame latent for unit viewing directions ``d (P, 3) -> (P, D, 3)``."""
        index, weight = self.blend(d)
        return torch.einsum("pk,pkdc->pdc", weight, self.latents[index])

    def latent(self, R: torch.Tensor, t: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """``z_o = R·L(d) + t`` for poses ``R (P, 3, 3)``, ``t (P, 3)`` and the camera centre
        ``camera (3,)`` or ``(P, 3)``, all in one frame. ``-> (P, D, 3)``."""
        return posed_latents([self], R, t, camera.expand_as(t), [len(t)])


def viewing_directions(R: torch.Tensor, t: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
    """Unit vector towards the camera in each object frame, ``Rᵀ(c − t)/‖·‖``.
    ``R (P, 3, 3)``, ``t, camera (P, 3) -> (P, 3)``."""
    toward = ((camera - t)[:, None, :] @ R)[:, 0]
    return toward / toward.norm(dim=1, keepdim=True).clamp_min(1e-12)


def posed_latents(tables: list[LatentTable], R: torch.Tensor, t: torch.Tensor, camera: torch.Tensor,
                  counts: list[int]) -> torch.Tensor:
    """``z_o = R·L(d) + t`` for consecutive groups of particles, group ``g`` (``counts[g]``
    particles) looked up in ``tables[g]``. The tables share one direction grid (those of one
    :class:`LatentCacheConfig` do), so the nearest-direction search runs once for all particles.
    ``R (P, 3, 3)``, ``t, camera (P, 3) -> (P, D, 3)``."""
    first = _one_grid(tables, "posed_latents")
    index, weight = first.blend(viewing_directions(R, t, camera))
    rows = [tab.latents[i] for tab, i in zip(tables, index.split(counts))]
    return blended(weight, torch.cat(rows), R, t)


def _one_grid(tables: list[LatentTable], who: str) -> LatentTable:
    """The first of ``tables``, once every one is seen to share its grid and neighbour count, as
    one nearest-direction search for all of them needs. Raises ValueError naming ``who``."""
    first = tables[0]
    if any(tab.grid is not first.grid or tab.neighbours != first.neighbours for tab in tables):
        raise ValueError(f"{who}: the tables differ in their directions or neighbours")
    return first


def blend(grid: DirectionGrid, neighbours: int, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``neighbours`` table directions of ``grid`` nearest each unit direction ``d (P, 3)``,
    weighted by inverse angle: ``index, weight (P, neighbours)``, each row's weights summing to 1."""
    index, cos = grid.nearest(d, neighbours)
    weight = 1.0 / (torch.arccos(cos.clamp(-1.0, 1.0)) + 1e-4)
    return index, weight / weight.sum(1, keepdim=True)


def blended(weight: torch.Tensor, rows: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``z_o = R·Σ_k w_k L_k + t``: the table rows ``rows (P, k, D, 3)`` blended by ``weight (P, k)``
    and posed at ``R (P, 3, 3), t (P, 3)``. ``-> (P, D, 3)``."""
    return transform_points(R, t, torch.einsum("pk,pkdc->pdc", weight, rows))


@dataclass(frozen=True)
class PackedTables:
    """The tables of a batch's particles as one block, for a lookup whose every input is a tensor
    (:mod:`model.inference.step_graph`): ``latents (T, D, 3)`` the tables one after another, and
    ``offset (P,)`` long the row where each particle's table begins. The tables share one grid."""

    latents: torch.Tensor
    offset: torch.Tensor
    grid: DirectionGrid
    neighbours: int

    @classmethod
    def of(cls, tables: list[LatentTable], counts: list[int]) -> "PackedTables":
        """The tables of consecutive groups of particles, group ``g`` (``counts[g]`` particles)
        looking up ``tables[g]``; a table met again is packed once."""
        first = _one_grid(tables, "PackedTables")
        starts: dict[int, int] = {}
        blocks = []
        for tab in tables:
            if id(tab) not in starts:
                starts[id(tab)] = sum(len(b) for b in blocks)
                blocks.append(tab.latents)
        latents = blocks[0] if len(blocks) == 1 else torch.cat(blocks)
        offset = torch.cat([torch.full((n,), starts[id(tab)], dtype=torch.long) for tab, n in zip(tables, counts)])
        return cls(latents, offset.to(latents.device), first.grid, first.neighbours)


def packed_latents(latents: torch.Tensor, offset: torch.Tensor, grid: DirectionGrid, neighbours: int,
                   R: torch.Tensor, t: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
    """:func:`posed_latents` of a :class:`PackedTables` ``(latents (T, D, 3), offset (P,))``: the
    particle ``p``'s latent from the table at rows ``offset[p]:``. ``R (P, 3, 3)``, ``t, camera
    (P, 3) -> (P, D, 3)``."""
    index, weight = blend(grid, neighbours, viewing_directions(R, t, camera))
    return blended(weight, latents[index + offset[:, None]], R, t)


@contextmanager
def table_label(label: str) -> Iterator[None]:
    """Name the tables built inside the block in their progress lines, e.g. ``"obj 3"``. Without
    one, :func:`load_or_build` names a table by its key's first digits."""
    token = _label.set(label)
    try:
        yield
    finally:
        _label.reset(token)


class BuildProgress:
    """Logs a table build's progress at INFO, every 10% of its ``total`` directions or every 5 s,
    whichever comes first, with the time so far and an estimate of the time left; then one line
    when it is done. Each record also carries its figures in ``extra["fields"]`` (the server's
    JSON log lines show them as keys)."""

    def __init__(self, label: str, total: int, clock: Callable[[], float] = time.monotonic):
        self.label, self.total, self.clock = label, total, clock
        self.start = self.reported_at = clock()
        self.reported = 0

    def update(self, done: int) -> None:
        """``done`` of the ``total`` directions are encoded."""
        now = self.clock()
        elapsed = now - self.start
        fields = {"table": self.label, "directions_done": done, "directions": self.total,
                  "elapsed_s": round(elapsed, 1)}
        if done >= self.total:
            log.info("latent table %s: %d directions in %.0f s", self.label, done, elapsed, extra={"fields": fields})
        elif done - self.reported >= self.total / 10 or now - self.reported_at >= 5.0:
            eta = elapsed / done * (self.total - done)
            log.info("latent table %s: %d/%d directions, %.0f s elapsed, ETA %.0f s", self.label, done, self.total,
                     elapsed, eta, extra={"fields": {**fields, "eta_s": round(eta, 1)}})
        else:
            return
        self.reported, self.reported_at = done, now


def build_table(
    points: torch.Tensor, normals: torch.Tensor, encode: Callable[[torch.Tensor], torch.Tensor],
    n_points: int, unit_m: float, config: LatentCacheConfig,
) -> LatentTable:
    """Render the object (network units, object frame) from every table direction and encode it,
    :data:`CHUNK` directions at a time, logging the progress (:class:`BuildProgress`).

    ``points, normals (M, 3)``; ``encode``: ``(B, N, 3) -> (B, D, 3)``.
    """
    grid = direction_grid(config.directions, points.device)
    n = len(grid.directions)
    progress = BuildProgress(_label.get() or "(unnamed)", n)
    latents = []
    for start in range(0, n, CHUNK):
        camera = grid.directions[start:start + CHUNK] * (config.distance_m / unit_m)
        b = len(camera)
        renders = partial_render(points, normals, torch.eye(3, device=points.device).expand(b, 3, 3),
                                 torch.zeros(b, 3, device=points.device), n_points, camera=camera)
        latents.append(encode(renders))
        progress.update(start + b)
    return LatentTable(grid, torch.cat(latents), config.neighbours)


def encoder_digest(model: torch.nn.Module, scene: bool = False) -> str:
    """SHA-256 of what a latent depends on in a score model: the encoder's weights and its
    encoder and cloud settings. The head is left out, so a head-only fine-tune keeps its tables.
    ``scene``: of a scene cloud's latent, which the model's own scene encoder makes where it has one
    (a table's latents never depend on that encoder)."""
    config = model.config.to_dict()
    encoder = model.scene_encoder if scene and model.scene_encoder is not None else model.encoder
    h = hashlib.sha256(json.dumps({"encoder": config["encoder"], "cloud": config["cloud"]}, sort_keys=True).encode())
    for name, tensor in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def table_key(encoder_hash: str, points: torch.Tensor, normals: torch.Tensor, config: LatentCacheConfig,
              bf16: bool, source: str = "") -> str:
    """SHA-256 of everything a table's latents depend on: the encoder (see :func:`encoder_digest`),
    the object cloud and the table settings. ``source`` (``ObjectCloud.source``) stands for the
    cloud where given: the digest of the mesh it was sampled from, which, unlike the samples'
    bytes, is the same on every CPU."""
    settings = {"format": FORMAT_VERSION, "encoder": encoder_hash, "bf16": bf16,
                "directions": config.directions, "distance_m": config.distance_m, "source": source}
    h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    if not source:
        for tensor in (points, normals):
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def table_file(folder: str | Path, key: str) -> Path:
    """Where the table of ``key`` (:func:`table_key`) lies in a cache folder."""
    return Path(folder) / f"{key[:40]}.safetensors"


def cached_table(key: str, config: LatentCacheConfig, device: torch.device) -> tuple[LatentTable, Path] | None:
    """The table for ``key`` (onto ``device``) and its file, from ``config.cache_dir`` or else a
    read-only folder; ``None`` where none holds it. A file of another key or an unreadable one is
    logged and passed over."""
    folders = ([Path(config.cache_dir)] if config.cache_dir is not None else []) + [Path(d) for d in config.read_only_dirs]
    for path in (table_file(folder, key) for folder in folders):
        if not path.exists():
            continue
        try:
            saved = load_file(str(path))
            if saved["key"].numpy().tobytes().decode() == key:
                return LatentTable(direction_grid(config.directions, device), saved["latents"].to(device),
                                   config.neighbours), path
            log.warning("latent cache %s belongs to another model or object; rebuilding it", path)
        except (SafetensorError, KeyError, UnicodeDecodeError, OSError, ValueError) as exc:
            log.warning("latent cache %s is unreadable (%s); rebuilding it", path, exc)
    return None


def load_or_build(key: str, build: Callable[[], LatentTable], config: LatentCacheConfig,
                  device: torch.device) -> LatentTable:
    """The table for ``key`` from ``config.cache_dir`` or a read-only folder (onto ``device``) if
    present there (:func:`cached_table`), else built (and saved in ``cache_dir``)."""
    found = cached_table(key, config, device)
    if found is not None:
        return found[0]
    with table_label(_label.get() or key[:12]):
        table = build()
    if config.cache_dir is not None:
        path = table_file(config.cache_dir, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        key_bytes = torch.frombuffer(bytearray(key.encode()), dtype=torch.uint8)
        save_file({"latents": table.latents.cpu().contiguous(), "key": key_bytes}, str(tmp))
        tmp.replace(path)  # atomic: a concurrent reader never sees half a file
    return table


def with_shipped_tables(config: LatentCacheConfig | None, checkpoint: str | Path) -> LatentCacheConfig | None:
    """``config`` that also reads the tables shipped beside ``checkpoint``, if it has any."""
    shipped = tables_beside(checkpoint)
    if config is None or not shipped.is_dir():
        return config
    return replace(config, read_only_dirs=(*config.read_only_dirs, shipped))


def symmetry_folders(config: LatentCacheConfig | None) -> tuple[tuple[Path, ...], Path | None]:
    """Where objects' near-symmetries (:func:`~model.data.shape_symmetry.cached_near_symmetries`)
    are read from and written to: beside the tables, read-only where those shipped with a model
    are, written in the cache folder; none without a latent cache."""
    if config is None:
        return (), None
    return tuple(Path(d) for d in config.read_only_dirs), None if config.cache_dir is None else Path(config.cache_dir)


def default_cache_dir() -> Path:
    """``$PARTICLEPOSE_CACHE_DIR``, else ``$XDG_CACHE_HOME/particlepose/latents``."""
    import os

    if os.environ.get("PARTICLEPOSE_CACHE_DIR"):
        return Path(os.environ["PARTICLEPOSE_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "particlepose" / "latents"
