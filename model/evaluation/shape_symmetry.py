"""Symmetries of an object's shape alone, found from its mesh.

A depth image shows geometry only. A box turned by 180° about any of its axes casts the same depth
as before, so no depth-based estimator can tell the two poses apart, yet ADD scores one of them as
a miss when the object is not declared symmetric (YCB-V's boxes are not, for their printed texture).
This module finds those turns, so that evaluation can say how much of an error is the shape's
ambiguity and how much is the estimator's.

Candidates are the turns by 360°/n (n = 2, 3, 4, 6, 8) about the principal axes of the surface
through its centroid (and, where two principal moments are equal and the axes in their plane
arbitrary, every 15° in that plane), and their products. A candidate is a symmetry when it moves the
surface onto itself: the mean distance from each turned surface sample to the nearest unturned one
is within ``tolerance`` diameters of the same distance between two independent samplings of the
unturned surface (the sampling's own floor, which an exact symmetry reaches).

Example:
    >>> import trimesh
    >>> from model.data.objects import make_object
    >>> mesh = trimesh.creation.box((0.10, 0.06, 0.03))
    >>> box = make_object(1, "box", mesh.vertices, mesh.faces)
    >>> len(shape_symmetries(box))  # the three 180° turns of a cuboid
    3
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.data.objects import ObjectModel, surface_samples

ORDERS = (2, 3, 4, 6, 8)


@dataclass(frozen=True)
class SymmetryConfig:
    samples: int = 8000  # surface samples each for the turned and the reference surface
    # Diameters above the sampling floor. Half turns about the principal axes of the 21 YCB-V and
    # the 10 bundled meshes (seed 0): the kept ones sit at most 0.0064 above it (YCB-V
    # 17), the nearest turns that are not kept are YCB-V 9's end-for-end turn (the potted meat can,
    # a rounded box with one distinguishable end) just above 0.007, then 0.0078 (YCB-V 4) and
    # 0.0079 (YCB-V 10): 9 is a borderline case of the rule.
    tolerance: float = 0.007
    seed: int = 0


def discrepancy(reference: cKDTree, points: np.ndarray, T: np.ndarray) -> float:
    """Mean distance from ``points (N, 3)`` moved by ``T (4, 4)`` to the nearest reference point."""
    return float(reference.query(points @ T[:3, :3].T + T[:3, 3])[0].mean())


def shape_symmetries(obj: ObjectModel, config: SymmetryConfig = SymmetryConfig()) -> np.ndarray:
    """``(S, 4, 4)`` the turns that map the shape onto itself, identity not listed, translation in
    metres, in the convention of ``ObjectModel.symmetries_discrete`` (pose ``H`` and ``H @ T`` cast
    the same depth). Near-continuous symmetries (a can's axis) come out as their 8-fold subgroup."""
    rng = np.random.default_rng(config.seed)
    points = surface_samples(obj, config.samples, rng)
    reference = cKDTree(surface_samples(obj, config.samples, rng))
    floor = discrepancy(reference, points, np.eye(4))
    limit = floor + config.tolerance * obj.diameter
    centre, moments, axes = principal_axes(obj)
    accepted = [np.eye(4)]
    for axis in candidate_axes(moments, axes):
        for n in ORDERS:
            T = turn(axis, 2 * np.pi / n, centre)
            if discrepancy(reference, points, T) <= limit:
                accepted.append(T)
    group = closure(accepted)
    kept = [T for T in group[1:] if discrepancy(reference, points, T) <= limit]
    return np.stack(kept) if kept else np.zeros((0, 4, 4))


def principal_axes(obj: ObjectModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The surface's centroid ``(3,)``, its second moments about it ``(3,)`` ascending, and their
    axes ``(3, 3)`` as columns: exact over the triangles, so that a box's axes are its edges'."""
    tri = obj.vertices[obj.faces]  # (F, 3, 3)
    area = obj.face_areas
    centre = obj.surface_centroid
    rel = tri - centre
    s = rel.sum(1)  # ∫ x xᵀ over a triangle = area / 12 (Σ vᵢ vᵢᵀ + (Σ vᵢ)(Σ vᵢ)ᵀ)
    second = np.einsum("f,fvi,fvj->ij", area, rel, rel) + np.einsum("f,fi,fj->ij", area, s, s)
    moments, axes = np.linalg.eigh(second / (12 * area.sum()))
    return centre, moments, axes


def candidate_axes(moments: np.ndarray, axes: np.ndarray, equal: float = 0.02) -> list[np.ndarray]:
    """The principal axes, and every 15° in the plane of two moments within ``equal`` of each other."""
    found = list(axes.T)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        if abs(moments[i] - moments[j]) <= equal * max(moments[j], 1e-12):
            found += [np.cos(a) * axes[:, i] + np.sin(a) * axes[:, j] for a in np.radians(np.arange(15, 180, 15))]
    return found


def turn(axis: np.ndarray, angle: float, centre: np.ndarray) -> np.ndarray:
    """``(4, 4)`` rotation by ``angle`` about ``axis (3,)`` through ``centre (3,)``."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    T[:3, 3] = centre - T[:3, :3] @ centre
    return T


def closure(transforms: list[np.ndarray], limit: int = 64) -> list[np.ndarray]:
    """The group the ``(4, 4)`` transforms generate (identity first), up to ``limit`` members:
    a box's three turns each found alone, with their products."""
    group = [np.eye(4)]
    frontier = list(transforms)
    while frontier and len(group) < limit:
        T = frontier.pop()
        if any(np.allclose(T, G, atol=1e-6) for G in group):
            continue
        group.append(T)
        frontier += [T @ G for G in group] + [G @ T for G in group]
    return group


def errors_up_to(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray,
                 symmetries: np.ndarray) -> np.ndarray:
    """ADD of each estimate ``R_e (P, 3, 3), t_e (P, 3)`` against the truth ``R_g, t_g``, the smallest
    over the identity and ``symmetries (S, 4, 4)`` applied to the estimate: ``(P,)``, the unit of
    ``points (M, 3)``."""
    truth = points @ R_g.T + t_g
    best = np.full(len(R_e), np.inf)
    for T in [np.eye(4), *symmetries]:
        moved = points @ T[:3, :3].T + T[:3, 3]
        est = np.einsum("pij,mj->pmi", R_e, moved) + t_e[:, None]
        best = np.minimum(best, np.linalg.norm(est - truth, axis=-1).mean(-1))
    return best

