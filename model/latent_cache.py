"""Object-frame latent tables: k = 1 fidelity with no object encoding during the Langevin steps.

The encoder is SE(3)-equivariant, so the latent of the object rendered at pose ``H = (R, t)`` is
``z_o(H) = R·L(d) + t``, where ``L(d)`` is the latent, in the object frame, of the points visible
from the viewing direction ``d`` (the unit vector from the object's origin towards the camera,
object frame). The visible set depends on ``d`` alone for a distant camera (DESIGN §4), so ``L``
is encoded once per object on a dense set of directions and looked up at every step.

A table is tied to the exact weights and object cloud it was encoded from: :func:`table_key`
hashes both (and every setting that changes the latents), and the on-disk cache is keyed by it.

Example:
    >>> d = fibonacci_sphere(100)
    >>> d.shape, bool(torch.allclose(d.norm(dim=1), torch.ones(100)))
    (torch.Size([100, 3]), True)
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .render import partial_render
from .se3 import transform_points

log = logging.getLogger(__name__)
FORMAT_VERSION = 1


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


@dataclass(frozen=True)
class LatentTable:
    """``directions (n, 3)`` unit vectors and ``latents (n, D, 3)``, object frame, network units."""

    directions: torch.Tensor
    latents: torch.Tensor
    neighbours: int

    def lookup(self, d: torch.Tensor) -> torch.Tensor:
        """Object-frame latent for unit viewing directions ``d (P, 3) -> (P, D, 3)``."""
        cos = d @ self.directions.T  # (P, n)
        if self.neighbours == 1:
            return self.latents[cos.argmax(1)]
        top, index = cos.topk(self.neighbours, dim=1)
        weight = 1.0 / (torch.arccos(top.clamp(-1.0, 1.0)) + 1e-4)
        weight = weight / weight.sum(1, keepdim=True)
        return torch.einsum("pk,pkdc->pdc", weight, self.latents[index])

    def latent(self, R: torch.Tensor, t: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """``z_o = R·L(d) + t`` for poses ``R (P, 3, 3)``, ``t (P, 3)`` and the camera centre
        ``camera (3,)``, all in one frame. ``-> (P, D, 3)``."""
        toward = ((camera - t)[:, None, :] @ R)[:, 0]  # Rᵀ(c − t): the camera in the object frame
        d = toward / toward.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return transform_points(R, t, self.lookup(d))


def build_table(
    points: torch.Tensor, normals: torch.Tensor, encode: Callable[[torch.Tensor], torch.Tensor],
    n_points: int, unit_m: float, config: LatentCacheConfig,
) -> LatentTable:
    """Render the object (network units, object frame) from every table direction and encode it.

    ``points, normals (M, 3)``; ``encode``: ``(B, N, 3) -> (B, D, 3)``.
    """
    directions = fibonacci_sphere(config.directions).to(points.device)
    n = len(directions)
    eye = torch.eye(3, device=points.device).expand(n, 3, 3)
    renders = partial_render(points, normals, eye, torch.zeros(n, 3, device=points.device), n_points,
                             camera=directions * (config.distance_m / unit_m))
    return LatentTable(directions, encode(renders), config.neighbours)


def model_digest(model: torch.nn.Module, model_config: dict) -> str:
    """SHA-256 of a model's configuration and weights."""
    h = hashlib.sha256(json.dumps(model_config, sort_keys=True).encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def table_key(model_hash: str, points: torch.Tensor, normals: torch.Tensor, config: LatentCacheConfig,
              bf16: bool) -> str:
    """SHA-256 of everything a table's latents depend on: the model (see :func:`model_digest`),
    the object cloud and the table settings."""
    settings = {"format": FORMAT_VERSION, "model": model_hash, "bf16": bf16,
                "directions": config.directions, "distance_m": config.distance_m}
    h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    for tensor in (points, normals):
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def load_or_build(key: str, build: Callable[[], LatentTable], config: LatentCacheConfig) -> LatentTable:
    """The table for ``key`` from ``config.cache_dir`` if present there, else built (and saved)."""
    path = None if config.cache_dir is None else Path(config.cache_dir) / f"{key[:40]}.safetensors"
    if path is not None and path.exists():
        try:
            saved = load_file(str(path))
            if saved["key"].numpy().tobytes().decode() == key:
                return LatentTable(saved["directions"], saved["latents"], config.neighbours)
            log.warning("latent cache %s belongs to another model or object; rebuilding it", path)
        except (SafetensorError, KeyError, UnicodeDecodeError, OSError) as exc:
            log.warning("latent cache %s is unreadable (%s); rebuilding it", path, exc)
    table = build()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        key_bytes = torch.frombuffer(bytearray(key.encode()), dtype=torch.uint8)
        save_file({"directions": table.directions.cpu().contiguous(), "latents": table.latents.cpu().contiguous(),
                   "key": key_bytes}, str(tmp))
        tmp.replace(path)  # atomic: a concurrent reader never sees half a file
    return table


def default_cache_dir() -> Path:
    """``$PARTICLEPOSE_CACHE_DIR``, else ``$XDG_CACHE_HOME/particlepose/latents``."""
    import os

    if os.environ.get("PARTICLEPOSE_CACHE_DIR"):
        return Path(os.environ["PARTICLEPOSE_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "particlepose" / "latents"
