"""The symmetries of an object as BOP19 scores it: ``models_info.json``'s discrete and continuous
symmetries, checked, and expanded into one list of rigid transforms (identity first)."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from model.data.objects import expand_symmetries

# × diameter: a point half the diameter from the axis travels at most this between sampled
# continuous rotations (bop_toolkit's max_sym_disc_step, whose ⌈π / step⌉ samples these are: a
# rule of the mesh's own farthest point gave object 1 of YCB-V another MSPD at one threshold).
SYMMETRY_STEP = 0.01
# A symmetry's rotation is taken as orthonormal within this (models_info.json rounds to ~6 digits).
_ORTHONORMAL_TOL = 1e-3


def discrete_symmetry(flat: Sequence[float], diameter: float, where: str) -> np.ndarray:
    """One ``symmetries_discrete`` entry (16 numbers, row-major ``[R | t; 0 0 0 1]``, t in mm) as a
    checked (4, 4) rigid transform. ``where`` names it in errors, e.g. ``"obj 5:
    symmetries_discrete[1]"``; raises ValueError if it is not a rotation and a translation within
    the diameter (an object turned onto itself cannot move farther)."""
    try:
        T = np.asarray(flat, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected 16 numbers, got {flat!r}") from None
    if T.size != 16 or not np.isfinite(T).all():
        raise ValueError(f"{where}: expected 16 finite numbers, got {T.size}")
    T = T.reshape(4, 4)
    if not np.allclose(T[3], [0, 0, 0, 1], atol=_ORTHONORMAL_TOL):
        raise ValueError(f"{where}: bottom row {T[3].tolist()} is not [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _ORTHONORMAL_TOL:
        raise ValueError(f"{where}: rotation not orthonormal")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{where}: rotation is a reflection (det {np.linalg.det(R):.3f})")
    if np.linalg.norm(T[:3, 3]) > diameter:
        raise ValueError(f"{where}: translation {np.linalg.norm(T[:3, 3]):.1f} mm is larger than the "
                         f"diameter {diameter:.1f} mm")
    out = T.copy()
    out[3] = [0, 0, 0, 1]
    return out


def continuous_symmetry(axis: Sequence[float], offset: Sequence[float], where: str) -> tuple[np.ndarray, np.ndarray]:
    """One ``symmetries_continuous`` entry as a checked ``(unit axis (3,), offset (3,) mm)``;
    ``where`` names it in errors."""
    axis = np.asarray(axis, dtype=np.float64).reshape(-1)
    offset = np.asarray(offset, dtype=np.float64).reshape(-1)
    if axis.size != 3 or not np.isfinite(axis).all() or np.linalg.norm(axis) == 0:
        raise ValueError(f"{where}: axis must be a non-zero 3-vector, got {axis.tolist()}")
    if offset.size != 3 or not np.isfinite(offset).all():
        raise ValueError(f"{where}: offset must be a 3-vector, got {offset.tolist()}")
    return axis / np.linalg.norm(axis), offset


def symmetries(info: dict, obj_id: int, step: float = SYMMETRY_STEP) -> np.ndarray:
    """Every symmetry transform of one object, identity first. ``info``: its ``models_info.json``
    entry (diameter and symmetries in mm). ``-> (S, 4, 4)``: each continuous rotation, sampled
    every 2π / ⌈π / step⌉ as bop_toolkit samples them, after each discrete symmetry (identity among
    both; :func:`~model.data.objects.expand_symmetries`). Raises ValueError naming the object and
    the field of a bad entry."""
    if "diameter" not in info:
        raise ValueError(f"obj {obj_id}: models_info has no 'diameter'")
    diameter = float(info["diameter"])
    discrete = [discrete_symmetry(flat, diameter, f"obj {obj_id}: symmetries_discrete[{i}]")
                for i, flat in enumerate(info.get("symmetries_discrete", []))]
    continuous = []
    for i, sym in enumerate(info.get("symmetries_continuous", [])):
        where = f"obj {obj_id}: symmetries_continuous[{i}]"
        if not isinstance(sym, dict) or "axis" not in sym or "offset" not in sym:
            raise ValueError(f"{where}: needs 'axis' and 'offset'")
        continuous.append(continuous_symmetry(sym["axis"], sym["offset"], where))
    return expand_symmetries(discrete, continuous, step)
