"""Ranking particles: by score and by latent proximity (paper §Particle selection), and jointly.

Every rule ranks ascending: a small final score norm (the paper's key) or denoising error means a
particle at a mode of the learned density; a small latent distance means its rendered object
latent sits on the scene latent. The ``joint`` rule (not the paper's) adds the two keys and the
fit residual of :mod:`model.inference.residual` (how far the observed points lie from the posed model),
each divided by its best value among the request's particles, so that no key's units weigh more:
a particle has to be good by all three. The residual's ratio counts to the fourth power: sensor
noise sets a floor under every pose's residual, so a pose that fits clearly worse is only 10-20%
worse by it, where the score key of a wrong pose can be 3 times the right one's. Any key can be
weighed by the depth check of :mod:`model.inference.verify` (not the paper's method either).

Example:
    >>> score = torch.tensor([[3.0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0]])
    >>> rank_order("score", score.norm(dim=-1), torch.tensor([0.1, 0.2])).tolist()
    [1, 0]
    >>> rank_order("latent", score.norm(dim=-1), torch.tensor([0.1, 0.2])).tolist()
    [0, 1]
    >>> rank_order("joint", torch.tensor([1.0, 1.1, 4.0]), torch.tensor([0.3, 0.11, 0.1])).tolist()
    [1, 0, 2]
    >>> rank_order("joint", torch.tensor([1.0, 1.1, 4.0]), torch.tensor([0.3, 0.11, 0.1]),
    ...            residual=torch.tensor([0.002, 0.02, 0.002])).tolist()
    [0, 2, 1]
"""
from __future__ import annotations

from typing import Literal

import torch

SelectionRule = Literal["score", "latent", "joint"]
RULES: tuple[str, ...] = ("score", "latent", "joint")


def ranking_norm(score: torch.Tensor, std: torch.Tensor, units: str = "score") -> torch.Tensor:
    """The ranking norm of final scores. ``units='score'`` is ``‖s‖``; ``'noise'`` is ``‖s ⊙ std‖``,
    the network's estimate of the standard-normal noise, in which a unit of rotation and a unit of
    translation count the same. ``score, std (P, 6) -> (P,)``."""
    if units == "score":
        return score.norm(dim=-1)
    if units == "noise":
        return (score * std).norm(dim=-1)
    raise ValueError(f"rank_units: unknown units '{units}', expected 'score' or 'noise'")


def latent_distance(z_s: torch.Tensor, z_o: torch.Tensor) -> torch.Tensor:
    """Mean distance between index-aligned latent vectors. ``(P, D, 3), (P, D, 3) -> (P,)``."""
    return (z_s - z_o).norm(dim=-1).mean(dim=-1)


# The power of the residual's ratio in the joint key. The records of 41 evaluation runs (own,
# held-out and real splits, exact and corrupted masks, three bundles, two seeds) ranked again gave
# ACC-0.1 by joint 0.7 points more on average than the plain ratio on the 28 synthetic runs and 3.0
# more on the 13 of the real frames, and at most 0.4 less on any run. Powers 3 to 8 were within 0.5
# of each other on average (docs/evaluation.md, "Which data chose each default").
RESIDUAL_POWER = 4


def joint_key(score_key: torch.Tensor, latent_dist: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
    """``score_key / min(score_key) + latent_dist / min(latent_dist) [+ (residual / min(residual))⁴]``
    over one request's particles: 2 (3 with the residual) for a particle best by every key, and the
    same whatever units each key is in. ``(P,), (P,), (P,) -> (P,)``; tensors or numpy arrays alike."""
    # Every key is positive; the tiny floor only keeps a degenerate zero from dividing by zero.
    def ratio(k):
        return k / (k.min() + 1e-12)

    key = ratio(score_key) + ratio(latent_dist)
    return key if residual is None else key + ratio(residual) ** RESIDUAL_POWER


def verified(key: torch.Tensor, violation: torch.Tensor | None, weight: float) -> torch.Tensor:
    """A ranking key weighed by the depth check (:mod:`model.inference.verify`): ``key × (1 + weight × violation)``,
    so that a pose the depth contradicts needs a proportionally better key to win. ``(P,), (P,) -> (P,)``;
    ``violation=None`` leaves the key as it is. Tensors or numpy arrays alike."""
    return key if violation is None else key * (1.0 + weight * violation)


def rank_key(rule: str, score_key: torch.Tensor, latent_dist: torch.Tensor,
             violation: torch.Tensor | None = None, weight: float = 0.0,
             residual: torch.Tensor | None = None) -> torch.Tensor:
    """What particles are sorted by under ``rule``, smaller first: the score rule's key (the final
    score norm or the denoising error, :class:`~model.inference.sampler.SamplerConfig` ``rank_units``), the
    latent distance, or both with the fit residual where given (:func:`joint_key`), weighed by
    ``violation`` (see :func:`verified`). ``(P,), (P,), (P,), (P,) -> (P,)``, the particles of one
    request."""
    if rule == "score":
        key = score_key
    elif rule == "latent":
        key = latent_dist
    elif rule == "joint":
        key = joint_key(score_key, latent_dist, residual)
    else:
        raise ValueError(f"selection: unknown rule '{rule}', expected one of {RULES}")
    return verified(key, violation, weight)


def rank_order(rule: str, score_key: torch.Tensor, latent_dist: torch.Tensor,
               violation: torch.Tensor | None = None, weight: float = 0.0,
               residual: torch.Tensor | None = None) -> torch.Tensor:
    """Particle indices, best first, by :func:`rank_key`; ties keep particle order.
    ``(P,), (P,), (P,) -> (P,)``."""
    return torch.sort(rank_key(rule, score_key, latent_dist, violation, weight, residual), stable=True).indices
