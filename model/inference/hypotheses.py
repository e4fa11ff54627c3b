"""A request's final particles as its answer: hypotheses ranked by the request's rule
(:mod:`model.inference.selection`), and the modes they fall into (:mod:`model.inference.modes`).

The stages below work on tensors and arrays; here their numbers become the request's
:class:`~model.inference.types.Hypothesis` and :class:`~model.inference.types.PoseMode` values.
"""
from __future__ import annotations

import numpy as np
import torch

from model.inference.modes import ModeConfig, ModeShape, find_modes, group
from model.inference.selection import rank_key
from model.inference.twins import below_seeds
from model.inference.types import Hypothesis, ObjectCloud, PoseMode


def ranked_hypotheses(rule: str, score_key: torch.Tensor, score_norm: torch.Tensor, latent_dist: torch.Tensor,
                      residual: torch.Tensor, violation: torch.Tensor | None, weight: float, R: torch.Tensor,
                      t: torch.Tensor, twin_of: dict[int, int] | None = None, twin_better: float = 0.2,
                      modes: ModeConfig = ModeConfig()) -> list[Hypothesis]:
    """One request's particles, best first under ``rule`` (ties in particle order): the poses
    ``R (P, 3, 3), t (P, 3)`` (camera frame, metres) with their ``score_key``, ``score_norm``,
    ``latent_dist`` (metres), ``residual`` (metres) and ``violation`` (or ``None``, unchecked),
    each ``(P,)``; ``weight`` the depth check's (:func:`~model.inference.selection.rank_key`);
    ``twin_of`` the particles that are twins built from others, below them unless their residual is
    lower by more than ``twin_better`` and their violation not higher than the ``modes`` tolerance
    (:func:`~model.inference.twins.below_seeds`)."""
    key = rank_key(rule, score_key, latent_dist, violation, weight, residual)
    if twin_of:
        key = below_seeds(key, residual, violation, twin_of, twin_better, modes.violation)
    order = torch.sort(key, stable=True).indices
    R_np, t_np = R.cpu().numpy(), t.cpu().numpy()
    return [
        Hypothesis(
            R=R_np[i].astype(np.float64), t=t_np[i].astype(np.float64), score_key=float(score_key[i]),
            score_norm=float(score_norm[i]), latent_distance=float(latent_dist[i]),
            rank_key=float(key[i]), rank=r + 1, particle=i,
            free_space_violation=None if violation is None else float(violation[i]),
            fit_residual=float(residual[i]), twin_of=(twin_of or {}).get(i),
        )
        for r, i in enumerate(order.tolist())
    ]


def first_mode_poses(ranked: list[Hypothesis], obj: ObjectCloud, config: ModeConfig, n: int) -> list[Hypothesis]:
    """The poses of the first ``n`` modes of the ``ranked`` hypotheses (:func:`pose_modes`'), without
    grouping the rest."""
    shape = obj.shape or ModeShape.of_points(obj.points)
    seeds = group(np.stack([h.R for h in ranked]), np.stack([h.t for h in ranked]), shape, config, limit=n)
    return [ranked[m[0]] for m in seeds]


def pose_modes(ranked: list[Hypothesis], obj: ObjectCloud, config: ModeConfig) -> list[PoseMode]:
    """The ``ranked`` hypotheses (every particle of a request, best first) grouped into modes by
    the object's shape (its samples' where it declares none), best first."""
    checked = ranked[0].free_space_violation is not None
    shape = obj.shape or ModeShape.of_points(obj.points)
    found = find_modes(np.stack([h.R for h in ranked]), np.stack([h.t for h in ranked]),
                       np.array([h.fit_residual for h in ranked]),
                       np.array([h.free_space_violation for h in ranked]) if checked else None, shape, config)
    return [PoseMode(ranked[m.members[0]], m.support, m.indistinguishable_from, shape.free_axis) for m in found]
