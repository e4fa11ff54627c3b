"""Twins by construction: each request's first modes turned by its object's near-symmetries.

A near-symmetry of a shape (:func:`~model.data.shape_symmetry.near_symmetries`: a box's half
turns, a can end over end) turns a pose into one whose depth differs by less than the sensor's
noise. The particles of a request seldom visit every such twin: of a plain box's four poses that
cast one depth, the truth was among 20 particles in 8 of 20 real targets (2026-12-24). A twin no
particle reached cannot be returned, however well the modes are grouped, so after the ranking the
engine builds them: the poses of the first ``RefineConfig.twins`` modes are turned by every
near-symmetry of the object, and each turn that no particle is near yet (within
``twin_reach_deg`` and a tenth of the object's size) takes the place of the worst-ranked particle
left, for at most half of the request's particles, never a mode's pose that was turned. The twins
are refined by ICP and ranked with the same keys as every particle, with one rule more: the
model's keys cannot tell twins apart (their surfaces differ by less than the depth's noise), so a
twin ranks above the mode it was turned from only where it fits the depth clearly better
(``RefineConfig.twin_better``); else it ranks just below (:func:`below_seeds`). One that fits as well is then flagged indistinguishable
(:mod:`model.inference.modes`), and one the depth rules out ranks further below.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from model.se3 import compose, rotation_angle


def posed(R: torch.Tensor, t: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose ``R (3, 3), t (3,)`` with the object turned by ``T (S, 4, 4)`` first, ``H @ T``:
    ``-> R (S, 3, 3), t (S, 3)``."""
    return compose(R, t, T[:, :3, :3], T[:, :3, 3])


def near(R: torch.Tensor, t: torch.Tensor, others_R: torch.Tensor, others_t: torch.Tensor, centre: torch.Tensor,
         reach: float, rotation: float) -> torch.Tensor:
    """Which of the poses ``others_R (P, 3, 3), others_t (P, 3)`` lie within ``rotation`` radians
    of ``R (3, 3), t (3,)`` and place the object's ``centre (3,)`` within ``reach``: ``(P,)`` bool."""
    placed = others_R @ centre + others_t
    return (rotation_angle(R, others_R) <= rotation) & ((placed - (R @ centre + t)).norm(dim=-1) <= reach)


@dataclass(frozen=True)
class TwinPlan:
    """Where the twins go: ``rows (C,)`` the batch rows (ascending) whose particles they replace,
    ``seeds (C,)`` the rows of the poses each was turned from, ``R (C, 3, 3), t (C, 3)`` their poses
    before ICP, in the rows' frame and unit."""

    rows: torch.Tensor
    seeds: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor

    def of_request(self, start: int, count: int) -> dict[int, int]:
        """The twins among a request's particles (rows ``start`` to ``start + count``), as
        ``{twin: the particle it was turned from}`` in the request's own indices."""
        return {int(r) - start: int(s) - start for r, s in zip(self.rows.tolist(), self.seeds.tolist())
                if start <= r < start + count}


def below_seeds(key, residual, violation, twin_of: dict[int, int], residual_margin: float,
                violation_tolerance: float):
    """One request's ranking keys ``key (P,)`` with each twin (``twin_of``: twin -> the particle it
    was turned from) kept just below that particle unless it fits clearly better: its fit residual
    ``residual (P,)`` lower by more than ``residual_margin`` of the particle's, and its
    free-space violation (``violation (P,)`` or None) not higher by more than ``violation_tolerance``.
    Tensors or numpy arrays (the engine's and evaluation's records'); a copy is returned.

    Example:
        >>> key = below_seeds(np.array([2.0, 1.0, 0.5]), np.array([3.0, 3.0, 2.0]), None, {1: 0, 2: 0}, 0.2, 0.05)
        >>> key.round(6).tolist()  # twin 1 fits as well: just below 0; twin 2 fits clearly better
        [2.0, 2.000002, 0.5]
    """
    key = key.clone() if isinstance(key, torch.Tensor) else np.array(key, dtype=np.float64)
    for twin, seed in twin_of.items():
        clearly = bool(residual[twin] < (1.0 - residual_margin) * residual[seed])
        if violation is not None:
            clearly = clearly and bool(violation[twin] <= violation[seed] + violation_tolerance)
        if not clearly and key[twin] < key[seed]:
            # Above the seed's key by more than a float32's rounding, so that no tie puts it first.
            key[twin] = key[seed] + max(abs(float(key[seed])) * 1e-6, 1e-12)
    return key


def plan(R: torch.Tensor, t: torch.Tensor, ranked: list[list[int]], seeds: list[list[int]],
         twins: list[torch.Tensor], objects: list[torch.Tensor], reach_deg: float) -> TwinPlan:
    """The twins of every request (module docstring). ``R (P, 3, 3), t (P, 3)``: the batch's
    particles; for each request, ``ranked`` its batch rows best first, ``seeds`` the rows of the
    modes' poses to turn, ``twins`` its object's near-symmetries ``(S, 4, 4)`` and ``objects`` its
    object's points ``(M, 3)``, all in the particles' frame and unit."""
    rows, from_rows, R_out, t_out = [], [], [], []
    rotation = math.radians(reach_deg)
    for order, turned, T, points in zip(ranked, seeds, twins, objects):
        if len(T) == 0 or not turned:
            continue
        centre, reach = points.mean(0), 0.1 * float((points.amax(0) - points.amin(0)).norm())
        kept_R, kept_t = R[order].clone(), t[order].clone()  # the request's poses, the twins placed included
        slots = [i for i in reversed(range(len(order))) if order[i] not in turned][: len(order) // 2]
        for seed in turned:
            for R_c, t_c in zip(*posed(R[seed], t[seed], T)):
                if not slots:
                    break
                already = near(R_c, t_c, kept_R, kept_t, centre, reach, rotation)
                if already.any():  # a particle is that twin already: it keeps its place
                    slots = [i for i in slots if not already[i]]
                    continue
                i = slots.pop(0)
                kept_R[i], kept_t[i] = R_c, t_c
                rows.append(order[i])
                from_rows.append(seed)
                R_out.append(R_c)
                t_out.append(t_c)
    if not rows:
        none = torch.zeros(0, dtype=torch.long, device=R.device)
        return TwinPlan(none, none, R.new_zeros((0, 3, 3)), R.new_zeros((0, 3)))
    order = torch.argsort(torch.tensor(rows)).to(R.device)
    return TwinPlan(torch.tensor(rows, device=R.device)[order], torch.tensor(from_rows, device=R.device)[order],
                    torch.stack(R_out)[order], torch.stack(t_out)[order])
