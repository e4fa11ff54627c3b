"""The second look: estimate again on the part of the scene cloud that the first estimate explains.

A segmenter's grown mask brings in background that the mask cleaning (:mod:`model.inference.clean`)
cannot tell from the object: a bin's wall, the table right under the object, a neighbour pressed
against it. On the held-out split with masks grown by 4 px, a perfect cleaner (every added pixel
farther than 1 cm from the object at its true pose removed) took the joint rule from 74.1% to
80.7%, level with exact masks (docs/history/2026-12-18.md, "Background left in the cloud"): what
a grown mask costs is the background left in the cloud, not the network or the ranking.

The first estimate's best poses say where the object is. A point that lies farther than
``within`` × the object's diameter from the surface of every one of the ``top`` best poses is
explained by none of them; when such points make up at least ``min_dropped`` of the cloud, the
whole estimate runs again on the rest, and its result replaces the first. Where the first estimate
explains less than ``min_kept`` of the cloud, it is the estimate that is in doubt, not the cloud,
and it stands. Not part of the paper's method; on in the ``default`` pipeline
(:mod:`model.inference.pipeline`).

An object sent as a 2D box carries its box's candidates (:class:`~model.inference.types.BoxRegion`):
its second look chooses among those, with the frame's other boxes (:func:`shared_clouds`), and
where that changes its cloud, estimates again from the first estimate's best pose and modes
(``shared_start_time``), as a tracked frame starts from the last one's: the first estimate, made
from the larger part of its object, says where the object is; the second looks closer.

Example:
    >>> from model.inference.residual import distance_field
    >>> cube = torch.rand(500, 3)
    >>> field = distance_field(cube)
    >>> scene = torch.cat([cube[:400], cube[:100] + torch.tensor([0.0, 0.0, 3.0])])  # 100 far away
    >>> keep = explained(field, scene, torch.eye(3)[None], torch.zeros(1, 3), within=0.1)
    >>> int(keep.sum()), bool(keep[:400].all())
    (400, True)
    >>> int(second_cloud(SecondLookConfig(), field, scene, torch.eye(3)[None], torch.zeros(1, 3)).sum())
    400
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.inference.residual import TRUNCATE, DistanceField, surface_distances


@dataclass(frozen=True)
class SecondLookConfig:
    top: int = 5  # best hypotheses of the first estimate whose surfaces can explain a point
    within: float = TRUNCATE  # diameters; at most the distance field's cap, residual.TRUNCATE
    # Share of the cloud left unexplained below which the first estimate stands: the second run
    # would see nearly the same cloud, at the cost of a whole estimate.
    min_dropped: float = 0.02
    min_kept: float = 0.5  # share explained below which the first estimate, not the cloud, is in doubt
    min_points: int = 32  # fewer explained points than this: the first estimate stands
    # A frame's boxes (shared_clouds) estimate again from their first estimates' best poses, at this
    # diffusion time, for this share of the full search's steps (as a tracked frame does); None:
    # a full search again.
    shared_start_time: float | None = 0.15
    # A box's second look gives way to its first estimate where the first's best pose fits the
    # second look's own cloud better than the second's best pose does by more than this share of
    # the second's fit (first_stands); None: the second look always replaces the first.
    first_fit_margin: float | None = 0.05

    def __post_init__(self):
        if self.top < 1:
            raise ValueError(f"second look top must be ≥ 1, got {self.top}")
        if not 0.0 < self.within <= TRUNCATE:
            raise ValueError(f"second look within must be in (0, {TRUNCATE}] diameters, got {self.within}")
        for name in ("min_dropped", "min_kept"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"second look {name} must be in [0, 1], got {getattr(self, name)}")
        if self.min_points < 1:
            raise ValueError(f"second look min_points must be ≥ 1, got {self.min_points}")
        if self.shared_start_time is not None and not 0.0 < self.shared_start_time <= 1.0:
            raise ValueError(f"second look shared_start_time must be in (0, 1] or None, got {self.shared_start_time}")
        if self.first_fit_margin is not None and not 0.0 <= self.first_fit_margin < 1.0:
            raise ValueError(f"second look first_fit_margin must be in [0, 1) or None, got {self.first_fit_margin}")


def nearest_surface(field: DistanceField, scene: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Each point of ``scene (N, 3)``'s capped distance to the nearest of the model posed by
    ``R (K, 3, 3), t (K, 3)`` (the field's units) -> ``(N,)``."""
    return surface_distances(field, scene, R, t).min(dim=0).values


def explained(field: DistanceField, scene: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
              within: float) -> torch.Tensor:
    """Which observed points ``scene (N, 3)`` lie within ``within`` diameters of the model posed by
    any of ``R (K, 3, 3), t (K, 3)`` (the field's units) -> ``(N,)`` bool. The field holds
    distances up to its cap, ``TRUNCATE`` diameters, so a point at the cap is explained by none."""
    return nearest_surface(field, scene, R, t) < field.cap * within / TRUNCATE


def second_cloud(config: SecondLookConfig, field: DistanceField, scene: torch.Tensor, R: torch.Tensor,
                 t: torch.Tensor) -> np.ndarray | None:
    """The points of ``scene (N, 3)`` the second look keeps, ``(N,)`` bool, given the first
    estimate's best poses ``R (K, 3, 3), t (K, 3)``, best first (only ``config.top`` count); ``None``
    where the first estimate stands."""
    keep = explained(field, scene, R[: config.top], t[: config.top], config.within).cpu().numpy()
    kept = keep.mean()
    if 1.0 - kept < config.min_dropped or kept < config.min_kept or keep.sum() < config.min_points:
        return None
    return keep


def shared_clouds(config: SecondLookConfig, fields: list[DistanceField], candidates: list[torch.Tensor],
                  poses: list[tuple[torch.Tensor, torch.Tensor]], firsts: list[np.ndarray]) -> list[np.ndarray | None]:
    """The second look of one frame's box queries: of each box's ``candidates[i] (C_i, 3)``, the
    points that its object's best poses ``poses[i] = (R (K, 3, 3), t (K, 3))`` explain (within
    ``config.within`` diameters of one's surface, as :func:`explained`) and that no other box's
    object explains nearer, ``(C_i,)`` bool. ``None`` where the first estimate stands: where fewer
    than ``config.min_points`` are left, or where they differ from the first cloud, ``firsts[i]
    (C_i,)`` bool, in under ``config.min_dropped`` of its points. Fields, points and poses in one unit.

    Boxes that overlap hold each other's points, and the box segmentation shares them out by the
    image alone; where two objects touch without a depth edge, one takes the other's face. A first
    estimate from what each box was given already says which surface is whose."""
    poses = [(R[: config.top], t[: config.top]) for R, t in poses]
    out = []
    for i, points in enumerate(candidates):
        own = nearest_surface(fields[i], points, *poses[i])
        keep = own < fields[i].cap * config.within / TRUNCATE
        for j, pose in enumerate(poses):
            if j != i:
                other = nearest_surface(fields[j], points, *pose)
                keep &= ~((other < own) & (other < fields[j].cap))
        keep = keep.cpu().numpy()
        changed = np.count_nonzero(keep != firsts[i]) / max(np.count_nonzero(firsts[i]), 1)
        out.append(keep if keep.sum() >= config.min_points and changed >= config.min_dropped else None)
    return out


def first_stands(config: SecondLookConfig, first_fit: float, second_fit: float) -> bool:
    """Whether a box's first estimate stands after its second look: where the first's best pose
    fits the second look's cloud, ``first_fit``, better than the second's best pose does,
    ``second_fit`` (fit residuals on the same sample of that cloud), by more than
    ``config.first_fit_margin`` of ``second_fit``. The shared second look starts from the first
    estimate's best pose and its modes, on a cloud that often differs from the first in a few
    points only, and its search can settle there on another mode of a (nearly) symmetric shape;
    where the first's pose explains the second look's own cloud clearly better, it is the better
    answer.

    Example:
        >>> config = SecondLookConfig(first_fit_margin=0.05)
        >>> first_stands(config, 0.0030, 0.0040), first_stands(config, 0.0039, 0.0040)
        (True, False)
    """
    return config.first_fit_margin is not None and first_fit < (1.0 - config.first_fit_margin) * second_fit


def _in_units(points: np.ndarray, R: np.ndarray, t: np.ndarray, unit_m: float, device: torch.device
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Camera-frame ``points (N, 3)`` and poses ``R (K, 3, 3), t (K, 3)`` in metres as float32
    tensors on ``device`` in network units of ``unit_m`` metres (the distance fields')."""
    return (torch.as_tensor(points, dtype=torch.float32, device=device) / unit_m,
            torch.as_tensor(R, dtype=torch.float32, device=device),
            torch.as_tensor(t, dtype=torch.float32, device=device) / unit_m)


def second_cloud_in_metres(config: SecondLookConfig, field: DistanceField, scene: np.ndarray, R: np.ndarray,
                           t: np.ndarray, unit_m: float, device: torch.device) -> np.ndarray | None:
    """:func:`second_cloud` of a request's scene cloud ``scene (N, 3)`` and its first estimate's
    best poses ``R (K, 3, 3), t (K, 3)``, best first, all in the camera frame, metres; ``field``
    in network units of ``unit_m`` metres, on ``device``."""
    return second_cloud(config, field, *_in_units(scene, R, t, unit_m, device))


def shared_clouds_in_metres(config: SecondLookConfig, fields: list[DistanceField], candidates: list[np.ndarray],
                            poses: list[tuple[np.ndarray, np.ndarray]], firsts: list[np.ndarray], unit_m: float,
                            device: torch.device) -> list[np.ndarray | None]:
    """:func:`shared_clouds` of one frame's box queries, their candidates and best poses in the
    camera frame, metres (as :func:`second_cloud_in_metres`)."""
    converted = [_in_units(c, R, t, unit_m, device) for c, (R, t) in zip(candidates, poses)]
    return shared_clouds(config, fields, [c for c, _, _ in converted], [(R, t) for _, R, t in converted], firsts)
