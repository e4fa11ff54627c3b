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

Near-symmetries (:func:`near_symmetries`) are the same turns judged within the depth's noise
instead: a turn is one where it moves the surface by at most ``tolerance_mm`` millimetres on
average, above the sampling floor (:class:`NearSymmetryConfig`). A can turned end over end, a
rounded box turned half a turn, a bottle whose front and back differ by their print: the depth of
one such pose fits its twin within the sensor's noise. An axis about which every turn (every
``family_step_deg``) is within the tolerance is a *free axis*: a can's, a bowl's, a marker's.

Example:
    >>> import trimesh
    >>> from model.data.objects import make_object
    >>> mesh = trimesh.creation.box((0.10, 0.06, 0.03))
    >>> box = make_object(1, "box", mesh.vertices, mesh.faces)
    >>> len(shape_symmetries(box))  # the three 180° turns of a cuboid
    3
    >>> can = make_object(2, "can", *(lambda m: (m.vertices, m.faces))(trimesh.creation.cylinder(0.03, 0.1, 64)))
    >>> near = near_symmetries(can)
    >>> near.free_axis is not None, len(near.turns)  # its axis, and the turn end over end
    (True, 1)
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.data.objects import ObjectModel, surface_samples

ORDERS = (2, 3, 4, 6, 8)

log = logging.getLogger(__name__)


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
    reference, points, floor = sampled_surface(obj, config.samples, config.samples, config.seed)
    limit = floor + config.tolerance * obj.diameter
    kept = turns_within(obj, lambda T: discrepancy(reference, points, T) <= limit)
    return np.stack(kept) if kept else np.zeros((0, 4, 4))


def sampled_surface(obj: ObjectModel, samples: int, reference_samples: int, seed: int) -> tuple[cKDTree, np.ndarray, float]:
    """What a turn is measured with: the tree of ``reference_samples`` surface samples, ``samples``
    more ``(samples, 3)`` drawn apart from them, and the mean distance from those to the tree (the
    sampling's floor, which an exact symmetry reaches), metres."""
    rng = np.random.default_rng(seed)
    points = surface_samples(obj, samples, rng)
    reference = cKDTree(surface_samples(obj, reference_samples, rng))
    return reference, points, discrepancy(reference, points, np.eye(4))


def turns_within(obj: ObjectModel, within: Callable[[np.ndarray], bool],
                 axis_ok: Callable[[np.ndarray], bool] = lambda axis: True) -> list[np.ndarray]:
    """The candidate turns ``within`` accepts (the turns by 360°/n about the principal axes that
    ``axis_ok`` takes, module docstring), with their products it accepts too: ``[(4, 4)]``, the
    identity not listed."""
    centre, moments, axes = principal_axes(obj)
    accepted = [T for axis in candidate_axes(moments, axes) if axis_ok(axis)
                for T in (turn(axis, 2 * np.pi / n, centre) for n in ORDERS) if within(T)]
    return [T for T in closure(accepted)[1:] if within(T)]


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



@dataclass(frozen=True)
class NearSymmetryConfig:
    """How :func:`near_symmetries` judges a turn. The tolerance is of the order of a depth sensor's
    noise at a metre (1-3 mm for a structured-light or time-of-flight camera). On the 21 YCB-V
    meshes (docs/evaluation.md, "Near-symmetries"), 2 mm keeps the turns the issue of 2026-12-24
    found the depth could not tell apart (a can end over end: 1.0-1.3 mm; the boxes' half turns:
    0.2-1.2 mm; the banana's half turn about its middle axis: 1.8 mm) and leaves out the mug's turns
    about its axis (its handle: 3.2 mm and more)."""

    tolerance_mm: float = 2.0  # mean surface displacement above the sampling floor
    samples: int = 2000  # turned surface samples
    reference_samples: int = 20000  # the surface they are measured against
    family_step_deg: float = 10.0  # a free axis holds at every turn of this step
    seed: int = 0

    def __post_init__(self):
        if not self.tolerance_mm > 0 or self.samples < 10 or self.reference_samples < 10:
            raise ValueError(f"near-symmetry tolerance_mm must be > 0 and samples ≥ 10, got {self.tolerance_mm}, "
                             f"{self.samples}, {self.reference_samples}")
        if not 0 < self.family_step_deg <= 90:
            raise ValueError(f"near-symmetry family_step_deg must be in (0, 90], got {self.family_step_deg}")


@dataclass(frozen=True)
class FreeAxis:
    """A line in the object frame about which every turn fits the depth as well: ``direction (3,)``
    unit, ``point (3,)`` on it, metres."""

    direction: np.ndarray
    point: np.ndarray

    def turns(self, step_deg: float = 10.0) -> np.ndarray:
        """``(n, 4, 4)`` the turns about the axis every ``step_deg``, the identity first."""
        return np.stack([turn(self.direction, np.radians(a), self.point) for a in np.arange(0.0, 360.0, step_deg)])


@dataclass(frozen=True)
class NearSymmetries:
    """An object's near-symmetries: ``turns (S, 4, 4)`` (object frame, metres; pose ``H`` and
    ``H @ T`` cast nearly the same depth), none a turn about the free axis or a product of one with
    another listed turn; ``displacement_mm (S,)`` each turn's mean surface displacement; ``free_axis``
    and its worst turn's displacement, or ``None``; the ``tolerance_mm`` they were found with."""

    turns: np.ndarray
    displacement_mm: tuple[float, ...]
    free_axis: FreeAxis | None
    free_axis_displacement_mm: float | None
    tolerance_mm: float

    @classmethod
    def none(cls, tolerance_mm: float = NearSymmetryConfig.tolerance_mm) -> "NearSymmetries":
        return cls(np.zeros((0, 4, 4)), (), None, None, tolerance_mm)

    @property
    def count(self) -> int:
        """The turns listed, and the free axis as one."""
        return len(self.turns) + (self.free_axis is not None)

    def to_json(self) -> dict:
        axis = self.free_axis
        return {"tolerance_mm": self.tolerance_mm, "turns": [T.tolist() for T in self.turns],
                "displacement_mm": list(self.displacement_mm),
                "free_axis": None if axis is None else {"direction": axis.direction.tolist(), "point": axis.point.tolist(),
                                                        "displacement_mm": self.free_axis_displacement_mm}}

    @classmethod
    def from_json(cls, data: dict) -> "NearSymmetries":
        turns = np.asarray(data["turns"], dtype=np.float64).reshape(-1, 4, 4)
        axis = data.get("free_axis")
        return cls(turns, tuple(float(d) for d in data["displacement_mm"]),
                   None if axis is None else FreeAxis(np.asarray(axis["direction"], dtype=np.float64),
                                                      np.asarray(axis["point"], dtype=np.float64)),
                   None if axis is None else float(axis["displacement_mm"]), float(data["tolerance_mm"]))


def near_symmetries(obj: ObjectModel, config: NearSymmetryConfig = NearSymmetryConfig()) -> NearSymmetries:
    """The turns that move the surface of ``obj`` by at most ``config.tolerance_mm`` on average
    (module docstring), and its free axis. Candidates as :func:`shape_symmetries`'. Raises
    ValueError for a mesh without area."""
    area = float(obj.face_areas.sum())
    if not np.isfinite(area) or area <= 0:
        raise ValueError(f"object {obj.obj_id} ({obj.name}): its mesh has no surface area")
    reference, points, floor = sampled_surface(obj, config.samples, config.reference_samples, config.seed)

    def excess_mm(T: np.ndarray) -> float:
        return 1000.0 * (discrepancy(reference, points, T) - floor)

    centre, _, axes = principal_axes(obj)
    limit = config.tolerance_mm
    free, free_mm = None, None
    for axis in axes.T:
        # A free axis holds at a quarter and a half turn first: most axes fail there, at two queries.
        if excess_mm(turn(axis, np.pi / 2, centre)) > limit or excess_mm(turn(axis, np.pi, centre)) > limit:
            continue
        worst = max(excess_mm(turn(axis, np.radians(a), centre)) for a in np.arange(config.family_step_deg, 360.0,
                                                                                      config.family_step_deg))
        if worst <= limit and (free_mm is None or worst < free_mm):
            free, free_mm = FreeAxis(axis / np.linalg.norm(axis), centre.copy()), worst
    kept, shifts = [], []
    for T in turns_within(obj, lambda T: excess_mm(T) <= limit,
                          lambda axis: free is None or abs(float(axis @ free.direction)) < 0.999):
        if about_axis(T, free) or any(about_axis(np.linalg.inv(K) @ T, free) for K in kept):
            continue  # a turn of the family, or a listed turn times one
        kept.append(T)
        shifts.append(round(excess_mm(T), 3))
    return NearSymmetries(np.stack(kept) if kept else np.zeros((0, 4, 4)), tuple(shifts), free,
                          None if free_mm is None else round(free_mm, 3), config.tolerance_mm)


def about_axis(T: np.ndarray, axis: FreeAxis | None) -> bool:
    """Whether ``T (4, 4)`` is a turn about ``axis`` (the identity included); False without one."""
    if axis is None:
        return False
    d, p = axis.direction, axis.point
    return bool(np.allclose(T[:3, :3] @ d, d, atol=1e-6) and np.allclose(T[:3, :3] @ p + T[:3, 3], p, atol=1e-7))


_found: dict[tuple[str, NearSymmetryConfig], NearSymmetries] = {}  # (mesh digest, config) -> found in this process


def near_symmetries_or_none(obj: ObjectModel, config: NearSymmetryConfig = NearSymmetryConfig()) -> NearSymmetries:
    """:func:`near_symmetries`, once per mesh and process, or none where the mesh gives none (no
    area, samples that fail): logged, naming the object, so that a degenerate mesh never stops a
    start-up."""
    key = (obj.digest, config)
    if key not in _found:
        try:
            _found[key] = near_symmetries(obj, config)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError, IndexError) as e:
            log.warning("object %s (%s): no near-symmetries found: %s", obj.obj_id, obj.name, e)
            _found[key] = NearSymmetries.none(config.tolerance_mm)
    return _found[key]


def near_symmetry_file(folder: str | Path, obj: ObjectModel, config: NearSymmetryConfig = NearSymmetryConfig()) -> Path:
    """Where an object's near-symmetries lie in a cache folder: keyed by its mesh and the settings."""
    settings = hashlib.sha256(json.dumps(asdict(config), sort_keys=True).encode()).hexdigest()[:12]
    return Path(folder) / "symmetries" / f"{obj.digest[:24]}-{settings}.json"


def cached_near_symmetries(obj: ObjectModel, folders: tuple[Path, ...] = (), writable: Path | None = None,
                           config: NearSymmetryConfig = NearSymmetryConfig()) -> NearSymmetries:
    """``obj``'s near-symmetries from the first of ``folders`` (then ``writable``) that holds them,
    else found now (:func:`near_symmetries_or_none`) and saved in ``writable`` where given. An
    unreadable file, and a folder that cannot be written, are logged and passed over."""
    for folder in (*folders, *([writable] if writable is not None else [])):
        path = near_symmetry_file(folder, obj, config)
        if path.is_file():
            try:
                return NearSymmetries.from_json(json.loads(path.read_text()))
            except (OSError, ValueError, KeyError, TypeError) as e:
                log.warning("near-symmetries %s are unreadable (%s); finding them again", path, e)
    found = near_symmetries_or_none(obj, config)
    if writable is not None:
        path = near_symmetry_file(writable, obj, config)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(found.to_json()))
            tmp.replace(path)  # atomic: a concurrent reader never sees half a file
        except OSError as e:  # found all the same: the next start finds them again
            log.warning("near-symmetries of object %s cannot be kept in %s: %s", obj.obj_id, path.parent, e)
    return found
