"""Pose hypotheses as modes: the ranked particles grouped into the poses the depth tells apart.

After the Langevin steps and ICP, most of a request's particles are near-copies of a few poses.
A mode is one such pose: the best-ranked particle not yet in a mode, with every other particle
within ``rotation_deg`` and ``translation`` of it, up to the object's declared symmetries
(models_info.json; a continuous one in closed form, :func:`rotation_gaps`). Modes come out in
rank order, so the first mode's pose is the best particle.

Depth shows shape, not print: a box turned half a turn, or a mug turned about its axis with the
handle out of sight, casts the same depth. Two modes are *indistinguishable* when they fit the depth
as well as each other within the sensor's noise: their fit residuals (:mod:`model.inference.residual`, the
observed points' distance to the posed surface) differ by at most ``residual`` times the smaller
(the residual of a right pose is the sensor's noise floor, so the tolerance is in units of the
noise), and their free-space violations (:mod:`model.inference.verify`) by at most ``violation``. A mode
that fits clearly better than the first is not flagged: the depth does tell them apart, and the
ranking weighed it against the model's own keys. No list of near-symmetries is consulted: they are
found in each image.

Example:
    >>> import numpy as np
    >>> from scipy.spatial.transform import Rotation
    >>> R = Rotation.from_euler("z", [[0], [3], [180], [183]], degrees=True).as_matrix()
    >>> t = np.zeros((4, 3))
    >>> shape = ModeShape(centre=np.zeros(3), diameter=0.1, rotations=np.eye(3)[None])
    >>> modes = find_modes(R, t, np.array([2e-3, 2.1e-3, 2.01e-3, 3e-3]), None, shape)
    >>> [m.members for m in modes], [m.indistinguishable_from for m in modes]
    ([(0, 1), (2, 3)], [(1,), (0,)])
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields, replace
from typing import TypeVar

import numpy as np

from model.data.objects import ObjectModel, symmetry_transformations


@dataclass(frozen=True)
class ModeConfig:
    """Tolerances of :func:`find_modes`. The two of indistinguishability were chosen on the
    synthetic splits (docs/evaluation.md, "Modes"): against the first guess (0.02, 0.02)
    they flag more of the held-out split's wrong first modes as indistinguishable from the true one,
    as often leave an object without a near-symmetry its first mode alone, and keep that at 96.7%
    of the own split's targets (at least 95% asked)."""

    rotation_deg: float = 15.0  # a particle joins a mode within this rotation of its pose
    translation: float = 0.1  # ... and within this many diameters between the object centres
    residual: float = 0.05  # indistinguishable: fit residuals within this share of the smaller
    violation: float = 0.01  # ... and free-space violations within this much

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"modes.{f.name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class ModeShape:
    """What grouping needs to know of an object: ``centre (3,)`` its surface centroid in its own
    frame (a symmetry of the surface leaves it in place), metres; ``diameter`` metres;
    ``rotations (S, 3, 3)`` its discrete symmetries' rotations, identity first; ``axis (3,)``
    the unit axis of its continuous symmetry, or ``None``."""

    centre: np.ndarray
    diameter: float
    rotations: np.ndarray
    axis: np.ndarray | None = None

    @classmethod
    def of(cls, model: ObjectModel) -> "ModeShape":
        """From a mesh and its models_info symmetries. A second continuous symmetry (a sphere's)
        is sampled every degree into the discrete rotations; the first is met exactly."""
        centre = model.surface_centroid
        axis = None
        if model.symmetries_continuous:
            axis = np.asarray(model.symmetries_continuous[0].axis, dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            model = replace(model, symmetries_continuous=model.symmetries_continuous[1:])
        return cls(centre, float(model.diameter), symmetry_transformations(model, math.radians(0.5))[:, :3, :3], axis)

    @classmethod
    def of_points(cls, points: np.ndarray) -> "ModeShape":
        """From surface samples ``(M, 3)`` alone: their mean, the bounding box's diagonal, no
        symmetry."""
        points = np.asarray(points, dtype=np.float64)
        return cls(points.mean(0), float(np.linalg.norm(np.ptp(points, axis=0))), np.eye(3)[None])


@dataclass(frozen=True)
class Mode:
    """``members``: the indices of the mode's particles in the ranked input, best first (the first
    is the mode's pose); ``indistinguishable_from``: the indices of the other modes that fit the
    depth as well, within the tolerances (:func:`indistinguishable`)."""

    members: tuple[int, ...]
    indistinguishable_from: tuple[int, ...]

    @property
    def support(self) -> int:
        return len(self.members)


def rotation_gaps(R: np.ndarray, others: np.ndarray, rotations: np.ndarray, axis: np.ndarray | None = None) -> np.ndarray:
    """Angle between a rotation ``R (3, 3)`` and each of ``others (P, 3, 3)``, the smallest over
    the symmetries applied to the other: each of ``rotations (S, 3, 3)``, after any turn about the
    unit ``axis (3,)`` where given. ``-> (P,)`` radians."""
    N = np.einsum("sij,kj,pkl->psil", rotations, R, others)  # D_s Rᵀ R_p: tr(Rᵀ R_p C D_s) = tr(N C)
    trace = np.einsum("psii->ps", N)
    if axis is not None:
        # tr(N C(θ)) for the turn C(θ) about a is aᵀNa + cos θ (tr N − aᵀNa) + sin θ tr(N [a]×),
        # whose largest value over θ is aᵀNa + the norm of the two coefficients.
        a = np.asarray(axis, dtype=np.float64)
        cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        along = np.einsum("i,psij,j->ps", a, N, a)
        twist = np.einsum("psij,ji->ps", N, cross)
        trace = along + np.hypot(trace - along, twist)
    return np.arccos(np.clip((trace.max(-1) - 1.0) / 2.0, -1.0, 1.0))


def centre_gaps(R: np.ndarray, t: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Distance between the object centres ``centre (3,)`` placed by every two poses
    ``R (P, 3, 3), t (P, 3)``: ``(P, P)``, the unit of ``t``."""
    placed = R @ centre + t
    return np.linalg.norm(placed[:, None] - placed[None], axis=-1)


def group(R: np.ndarray, t: np.ndarray, shape: ModeShape, config: ModeConfig = ModeConfig()) -> list[tuple[int, ...]]:
    """Particles ``R (P, 3, 3), t (P, 3)`` (metres), best-ranked first, into modes: the best
    particle left seeds a mode, and takes every particle left within both tolerances of it.
    ``-> [members]``, each ascending, the seed first, the modes in the order of their seeds."""
    close = centre_gaps(R, t, shape.centre) <= config.translation * shape.diameter
    left = np.ones(len(R), dtype=bool)
    out = []
    for seed in range(len(R)):
        if left[seed]:
            # The rotations only of the particles left and near: a seed costs P · S, not P² · S.
            ask = np.flatnonzero(left & close[seed])
            turned = rotation_gaps(R[seed], R[ask], shape.rotations, shape.axis) <= math.radians(config.rotation_deg)
            members = ask[turned]
            left[members] = False
            out.append(tuple(int(m) for m in members))
    return out


def indistinguishable(residual: np.ndarray, violation: np.ndarray | None,
                      config: ModeConfig = ModeConfig()) -> np.ndarray:
    """Which modes fit the depth as well as which: ``residual (M,)`` and ``violation (M,)`` (or
    ``None``, unchecked) of each mode's pose -> ``(M, M)`` bool, symmetric, True where the two
    residuals differ by at most ``residual`` times the smaller and the violations by at most
    ``violation``; False on the diagonal."""
    residual = np.asarray(residual, dtype=np.float64)
    same = np.abs(residual[:, None] - residual[None]) <= config.residual * np.minimum(residual[:, None], residual[None])
    if violation is not None:
        violation = np.asarray(violation, dtype=np.float64)
        same &= np.abs(violation[:, None] - violation[None]) <= config.violation
    np.fill_diagonal(same, False)
    return same


def find_modes(R: np.ndarray, t: np.ndarray, residual: np.ndarray, violation: np.ndarray | None,
               shape: ModeShape, config: ModeConfig = ModeConfig()) -> list[Mode]:
    """The modes of one request's particles, given best-ranked first: ``R (P, 3, 3)``,
    ``t (P, 3)`` metres, ``residual (P,)`` metres, ``violation (P,)`` or ``None``. A mode is judged
    by its first member's fit."""
    members = group(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64), shape, config)
    seeds = [m[0] for m in members]
    same = indistinguishable(np.asarray(residual)[seeds], None if violation is None else np.asarray(violation)[seeds],
                             config)
    return [Mode(m, tuple(int(j) for j in np.flatnonzero(row))) for m, row in zip(members, same)]


M = TypeVar("M")  # a mode: Mode, or a mode of hypotheses


def first_modes(modes: list[M], n: int) -> list[M]:
    """The first ``n`` modes (all where ``n`` is 0 or more than there are), their
    ``indistinguishable_from`` keeping only the modes kept: of :class:`Mode` or of any frozen
    dataclass with that field (the estimator's ``PoseMode``)."""
    kept = modes[: n or len(modes)]
    return [replace(m, indistinguishable_from=tuple(j for j in m.indistinguishable_from if j < len(kept))) for m in kept]
