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
noise), and their free-space violations (:mod:`model.inference.verify`) by at most ``violation``, and
(``ModeConfig.near_symmetric_only``) one is the other turned by a near-symmetry of the object's
shape (:func:`~model.data.shape_symmetry.near_symmetries`): a shape without one has no mode
flagged, however alike two wrong poses fit. A mode that fits clearly better than the first is not
flagged: the depth does tell them apart, and the ranking weighed it against the model's own keys.
Where the shape has a free axis (a can's), particles turned about it are one mode, and each mode
carries the axis: every turn about it fits as well.

Example:
    >>> import numpy as np
    >>> from scipy.spatial.transform import Rotation
    >>> R = Rotation.from_euler("z", [[0], [3], [180], [183]], degrees=True).as_matrix()
    >>> t = np.zeros((4, 3))
    >>> half = np.diag([-1.0, -1.0, 1.0, 1.0])  # the shape's near-symmetry: a half turn about z
    >>> shape = ModeShape(centre=np.zeros(3), diameter=0.1, rotations=np.eye(3)[None], twins=half[None])
    >>> modes = find_modes(R, t, np.array([2e-3, 2.1e-3, 2.01e-3, 3e-3]), None, shape)
    >>> [m.members for m in modes], [m.indistinguishable_from for m in modes]
    ([(0, 1), (2, 3)], [(1,), (0,)])
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields, replace
from typing import TypeVar

import numpy as np

from model.data.objects import ObjectModel, symmetry_transformations
from model.data.shape_symmetry import FreeAxis, NearSymmetries, near_symmetries_or_none


@dataclass(frozen=True)
class ModeConfig:
    """Tolerances of :func:`find_modes`. The two of indistinguishability were chosen on the
    held-out settings split of the 21 YCB-V objects (docs/evaluation.md, "Modes"): with flags
    between near-symmetric twins only, 0.10 / 0.05 puts the truth in the set a caller acts on in
    80.6% of its targets against 73.9% at the earlier 0.05 / 0.01 (in sets of 1.90 modes against
    1.25, the objects' near-symmetries allowing 2.37), and does not lose on the real frames
    (99.2% against 96.5%)."""

    rotation_deg: float = 15.0  # a particle joins a mode within this rotation of its pose
    translation: float = 0.1  # ... and within this many diameters between the object centres
    residual: float = 0.10  # indistinguishable: fit residuals within this share of the smaller
    violation: float = 0.05  # ... and free-space violations within this much
    # ... and one a near-symmetry's turn of the other (module docstring). False flags any two modes
    # that fit alike (docs/evaluation.md, "Modes").
    near_symmetric_only: bool = True

    def __post_init__(self):
        if not isinstance(self.near_symmetric_only, bool):
            raise ValueError(f"modes.near_symmetric_only must be true or false, got {self.near_symmetric_only!r}")
        for f in fields(self):
            if f.name == "near_symmetric_only":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"modes.{f.name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class ModeShape:
    """What grouping needs to know of an object: ``centre (3,)`` its surface centroid in its own
    frame (a symmetry of the surface leaves it in place), metres; ``diameter`` metres;
    ``rotations (S, 3, 3)`` its discrete symmetries' rotations, identity first; ``axis (3,)``
    the unit axis of its continuous symmetry, declared or else its free axis, or ``None``;
    ``twins (T, 4, 4)`` its near-symmetries that are not declared symmetries (object frame,
    metres); ``free_axis`` its free axis, or ``None``."""

    centre: np.ndarray
    diameter: float
    rotations: np.ndarray
    axis: np.ndarray | None = None
    twins: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    free_axis: FreeAxis | None = None

    @classmethod
    def of(cls, model: ObjectModel, near: NearSymmetries | None = None) -> "ModeShape":
        """From a mesh, its models_info symmetries and its near-symmetries (found now where
        ``near`` is None, :func:`~model.data.shape_symmetry.near_symmetries_or_none`). A second
        continuous symmetry (a sphere's) is sampled every degree into the discrete rotations; the
        first is met exactly. A near-symmetry within 5° of a declared one is no twin: it makes the
        same mode."""
        near = near_symmetries_or_none(model) if near is None else near
        centre = model.surface_centroid
        axis = None
        if model.symmetries_continuous:
            axis = np.asarray(model.symmetries_continuous[0].axis, dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            model = replace(model, symmetries_continuous=model.symmetries_continuous[1:])
        elif near.free_axis is not None:
            axis = near.free_axis.direction
        rotations = symmetry_transformations(model, math.radians(0.5))[:, :3, :3]
        twins = [T for T in near.turns if rotation_gaps(T[:3, :3], np.eye(3)[None], rotations, axis)[0] > math.radians(5)]
        return cls(centre, float(model.diameter), rotations, axis, np.stack(twins) if twins else np.zeros((0, 4, 4)),
                   near.free_axis)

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
    left_out: int = 0  # modes indistinguishable from this one that a cut (first_modes) left out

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


def group(R: np.ndarray, t: np.ndarray, shape: ModeShape, config: ModeConfig = ModeConfig(),
          limit: int | None = None) -> list[tuple[int, ...]]:
    """Particles ``R (P, 3, 3), t (P, 3)`` (metres), best-ranked first, into modes: the best
    particle left seeds a mode, and takes every particle left within both tolerances of it.
    ``-> [members]``, each ascending, the seed first, the modes in the order of their seeds; the
    first ``limit`` modes only, where given."""
    close = centre_gaps(R, t, shape.centre) <= config.translation * shape.diameter
    left = np.ones(len(R), dtype=bool)
    out = []
    for seed in range(len(R)):
        if limit is not None and len(out) == limit:
            break
        if left[seed]:
            # The rotations only of the particles left and near: a seed costs P · S, not P² · S.
            ask = np.flatnonzero(left & close[seed])
            turned = rotation_gaps(R[seed], R[ask], shape.rotations, shape.axis) <= math.radians(config.rotation_deg)
            members = ask[turned]
            left[members] = False
            out.append(tuple(int(m) for m in members))
    return out


def twin_pairs(R: np.ndarray, t: np.ndarray, shape: ModeShape, config: ModeConfig = ModeConfig()) -> np.ndarray:
    """Which of the poses ``R (M, 3, 3), t (M, 3)`` are a near-symmetry's turn of which: ``(M, M)``
    bool, symmetric, True where one pose turned by one of ``shape.twins`` lies within the mode
    tolerances of the other (up to the declared symmetries); False on the diagonal."""
    M = len(R)
    pairs = np.zeros((M, M), dtype=bool)
    if len(shape.twins) == 0 or M < 2:
        return pairs
    close = centre_gaps(R, t, shape.centre) <= config.translation * shape.diameter
    for i in range(M):
        for T in shape.twins:
            pairs[i] |= rotation_gaps(R[i] @ T[:3, :3], R, shape.rotations, shape.axis) <= math.radians(config.rotation_deg)
    pairs &= close
    pairs |= pairs.T
    np.fill_diagonal(pairs, False)
    return pairs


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
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    members = group(R, t, shape, config)
    seeds = [m[0] for m in members]
    same = indistinguishable(np.asarray(residual)[seeds], None if violation is None else np.asarray(violation)[seeds],
                             config)
    if config.near_symmetric_only:
        same &= twin_pairs(R[seeds], t[seeds], shape, config)
    return [Mode(m, tuple(int(j) for j in np.flatnonzero(row))) for m, row in zip(members, same)]


M = TypeVar("M")  # a mode: Mode, or a mode of hypotheses


def first_modes(modes: list[M], n: int) -> list[M]:
    """The first ``n`` modes (all where ``n`` is 0 or more than there are), their
    ``indistinguishable_from`` keeping only the modes kept and ``left_out`` counting the others:
    of :class:`Mode` or of any frozen dataclass with those fields (the estimator's ``PoseMode``)."""
    kept = modes[: n or len(modes)]
    return [replace(m, indistinguishable_from=tuple(j for j in m.indistinguishable_from if j < len(kept)),
                    left_out=m.left_out + sum(j >= len(kept) for j in m.indistinguishable_from)) for m in kept]
