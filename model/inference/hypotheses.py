"""A request's final particles as its answer: hypotheses ranked by the request's rule
(:mod:`model.inference.selection`), and the modes they fall into (:mod:`model.inference.modes`).

The stages below work on tensors and arrays; here their numbers become the request's
:class:`~model.inference.types.Hypothesis` and :class:`~model.inference.types.PoseMode` values.
"""
from __future__ import annotations

import numpy as np
import torch

from model.inference.modes import ModeConfig, ModeShape, find_modes
from model.inference.selection import rank_key
from model.inference.types import Hypothesis, ObjectCloud, PoseMode


def ranked_hypotheses(rule: str, score_key: torch.Tensor, score_norm: torch.Tensor, latent_dist: torch.Tensor,
                      residual: torch.Tensor, violation: torch.Tensor | None, weight: float, R: torch.Tensor,
                      t: torch.Tensor) -> list[Hypothesis]:
    """One request's particles, best first under ``rule`` (ties in particle order): the poses
    ``R (P, 3, 3), t (P, 3)`` (camera frame, metres) with their ``score_key``, ``score_norm``,
    ``latent_dist`` (metres), ``residual`` (metres) and ``violation`` (or ``None``, unchecked),
    each ``(P,)``; ``weight`` the depth check's (:func:`~model.inference.selection.rank_key`)."""
    key = rank_key(rule, score_key, latent_dist, violation, weight, residual)
    order = torch.sort(key, stable=True).indices
    R_np, t_np = R.cpu().numpy(), t.cpu().numpy()
    return [
        Hypothesis(
            R=R_np[i].astype(np.float64), t=t_np[i].astype(np.float64), score_key=float(score_key[i]),
            score_norm=float(score_norm[i]), latent_distance=float(latent_dist[i]),
            rank_key=float(key[i]), rank=r + 1, particle=i,
            free_space_violation=None if violation is None else float(violation[i]),
            fit_residual=float(residual[i]),
        )
        for r, i in enumerate(order.tolist())
    ]


def pose_modes(ranked: list[Hypothesis], obj: ObjectCloud, config: ModeConfig) -> list[PoseMode]:
    """The ``ranked`` hypotheses (every particle of a request, best first) grouped into modes by
    the object's shape (its samples' where it declares none), best first."""
    checked = ranked[0].free_space_violation is not None
    shape = obj.shape or ModeShape.of_points(obj.points)
    found = find_modes(np.stack([h.R for h in ranked]), np.stack([h.t for h in ranked]),
                       np.array([h.fit_residual for h in ranked]),
                       np.array([h.free_space_violation for h in ranked]) if checked else None, shape, config)
    return [PoseMode(ranked[m.members[0]], m.support, m.indistinguishable_from) for m in found]
