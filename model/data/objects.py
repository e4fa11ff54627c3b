"""Object models from a BOP "models" folder: meshes, models_info.json and object point clouds.

A BOP models folder holds ``obj_XXXXXX.ply`` (millimetres, origin at the bounding-box centre)
and ``models_info.json``. This project adds an optional ``models_names.json`` ({"1": "duck"})
beside them; BOP readers ignore it, and folders without it (e.g. Linemod's) get names like
``obj_000001``.
"""
from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import pdist

from model.data.bop import MM, write_json_text

MODELS_INFO = "models_info.json"
MODELS_NAMES = "models_names.json"


def model_filename(obj_id: int) -> str:
    """BOP's mesh file name for an object id."""
    return f"obj_{obj_id:06d}.ply"


@dataclass(frozen=True)
class ContinuousSymmetry:
    """Rotation by any angle about ``axis`` (unit, model frame) through ``offset`` (m)."""

    axis: np.ndarray
    offset: np.ndarray


@dataclass(frozen=True)
class ObjectModel:
    """One object of a models folder, in metres.

    vertices: (V, 3) float64 m, model frame; faces: (F, 3) int64 with outward (counter-clockwise)
    winding. diameter: largest vertex-to-vertex distance in m. bbox_min / bbox_size: (3,) m.
    symmetries_discrete: (S, 4, 4) float64 transforms T with the translation in m, such that
    the posed object looks the same under pose H and H @ T. Identity is not listed.
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    diameter: float
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple[ContinuousSymmetry, ...] = ()
    symmetric_declared: bool | None = None

    @property
    def symmetric(self) -> bool:
        """Whether ADD-S applies: models_info's ``symmetric_bop_toolkit`` where it is given (bop_toolkit's
        per-dataset list, which names objects whose symmetry transforms are not listed), else True
        when models_info lists any symmetry."""
        if self.symmetric_declared is not None:
            return self.symmetric_declared
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0

    @cached_property
    def digest(self) -> str:
        """SHA-256 of the geometry as loaded (vertices and faces). Everything sampled from it (face
        normals, areas, the object cloud) differs in its last bits between CPUs, whose SIMD paths
        round sums and square roots differently; the loaded geometry does not."""
        h = hashlib.sha256(np.ascontiguousarray(self.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.faces, dtype=np.int64).tobytes())
        return h.hexdigest()

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas in m^2."""
        return 0.5 * np.linalg.norm(self._face_cross, axis=1)

    @cached_property
    def surface_centroid(self) -> np.ndarray:
        """(3,) the area-weighted centroid of the surface, m: a symmetry of the surface leaves it
        in place."""
        tri = self.vertices[self.faces]
        return (self.face_areas[:, None] * tri.mean(1)).sum(0) / self.face_areas.sum()

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F,) x 3 unit outward normals (zero for degenerate faces)."""
        n = self._face_cross
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(F, 3) triangle centroids in m."""
        return self.vertices[self.faces].mean(axis=1)

    @cached_property
    def _face_cross(self) -> np.ndarray:
        v = self.vertices[self.faces]
        return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def object_cloud(
    obj: ObjectModel, max_points: int, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``max_points`` surface points (M, 3) m and their unit face normals (M, 3).

    With at least max_points faces, they are face centroids, the faces drawn without replacement
    with probability proportional to their area, so the cloud covers the surface evenly even where
    a mesh has denser triangles. A coarser mesh (a CAD box has 12 faces) gets points drawn
    uniformly over its surface instead: its centroids alone would leave most of the surface
    farther from any point than ICP, the fit residual and the second look can bridge. rng None
    uses a fixed seed (0), so repeated calls agree.
    """
    if max_points <= 0:
        raise ValueError(f"max_points must be > 0, got {max_points}")
    count = len(obj.faces)
    rng = np.random.default_rng(0) if rng is None else rng
    if is_coarse(obj, max_points):
        points, face = _surface_draw(obj, max_points, rng)
        return points, obj.face_normals[face]
    if count == max_points:
        return obj.face_centroids.copy(), obj.face_normals.copy()
    # Gumbel top-k: the k largest log(area) + Gumbel noise are an area-weighted draw without
    # replacement; zero-area faces get -inf and are never drawn.
    with np.errstate(divide="ignore"):
        keys = np.log(obj.face_areas) + rng.gumbel(size=count)
    chosen = np.argpartition(-keys, max_points - 1)[:max_points]
    return obj.face_centroids[chosen], obj.face_normals[chosen]


def is_coarse(obj: ObjectModel, max_points: int) -> bool:
    """Whether :func:`object_cloud` draws surface points for ``obj`` rather than face centroids."""
    return len(obj.faces) < max_points


def surface_samples(obj: ObjectModel, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points spread uniformly over the surface (area-weighted), metres, model frame."""
    return _surface_draw(obj, count, rng)[0]


def _surface_draw(obj: ObjectModel, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """:func:`surface_samples` and the face each point lies on, ``(count,)``."""
    tri = obj.vertices[obj.faces]
    face = rng.choice(len(obj.faces), size=count, p=obj.face_areas / obj.face_areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    points = (1 - s)[:, None] * tri[face, 0] + (s * (1 - r2))[:, None] * tri[face, 1] + (s * r2)[:, None] * tri[face, 2]
    return points, face


def symmetry_transformations(obj: ObjectModel, max_step: float = 0.01) -> np.ndarray:
    """(S, 4, 4) all symmetry transforms, identity first, t in m (:func:`expand_symmetries`)."""
    return expand_symmetries(obj.symmetries_discrete, [(s.axis, s.offset) for s in obj.symmetries_continuous],
                             max_step)


def expand_symmetries(discrete: np.ndarray, continuous: Sequence[tuple[np.ndarray, np.ndarray]],
                      max_step: float = 0.01) -> np.ndarray:
    """Every symmetry transform, identity first, in the unit of the translations given:
    ``discrete (S, 4, 4)`` the listed transforms (identity not among them), ``continuous`` the
    ``(unit axis (3,), offset (3,))`` of each continuous symmetry. ``-> (N, 4, 4)``.

    A continuous symmetry becomes ceil(pi / max_step) rotations about its axis through its offset,
    so that no surface point moves more than about max_step x diameter between neighbours; each
    is combined with every discrete one, as the BOP toolkit's ``get_symmetry_transformations``
    does (continuous after discrete, discrete-major).
    """
    listed = [np.eye(4)] + [np.asarray(T, dtype=np.float64) for T in discrete]
    turns = [np.eye(4)]
    for axis, offset in continuous:
        steps = int(math.ceil(math.pi / max_step))
        for i in range(1, steps):
            R = _axis_angle_matrix(axis, 2.0 * math.pi * i / steps)
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset
            turns.append(T)
    return np.stack([c @ d for d in listed for c in turns])


def mesh_info(vertices_mm: np.ndarray) -> dict[str, float]:
    """BOP models_info geometry fields (diameter, min_x.., size_x..) of (V, 3) vertices in mm."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 2:
        raise ValueError(f"vertices must have shape (V >= 2, 3), got {v.shape}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    try:
        extreme = v[ConvexHull(v).vertices]  # the farthest pair lies on the hull
    except QhullError:  # flat or degenerate: fall back to all vertices
        extreme = v
    info = {"diameter": float(pdist(extreme).max())}
    for axis, name in enumerate("xyz"):
        info[f"min_{name}"] = float(lo[axis])
        info[f"size_{name}"] = float(hi[axis] - lo[axis])
    return info


def read_models_info(path: Path | str) -> dict[int, dict]:
    """models_info.json with int keys; raises ValueError naming a missing ``diameter``."""
    path = Path(path)
    raw = json.loads(path.read_text())
    info = {int(k): v for k, v in raw.items()}
    for obj_id, entry in info.items():
        if "diameter" not in entry:
            raise ValueError(f"{path}: object {obj_id} has no 'diameter'")
    return info


def load_models(folder: Path | str, obj_ids: Iterable[int] | None = None) -> dict[int, ObjectModel]:
    """All (or the listed) objects of a BOP models folder, keyed by obj_id, in metres."""
    folder = Path(folder)
    info_path = folder / MODELS_INFO
    if not info_path.is_file():
        raise ValueError(f"{folder} is not a BOP models folder: {MODELS_INFO} is missing")
    info = read_models_info(info_path)
    names_path = folder / MODELS_NAMES
    names = {int(k): str(v) for k, v in json.loads(names_path.read_text()).items()} if names_path.is_file() else {}
    wanted = sorted(info) if obj_ids is None else sorted(obj_ids)
    models = {}
    for obj_id in wanted:
        if obj_id not in info:
            raise ValueError(f"object {obj_id} is not in {info_path}")
        models[obj_id] = _load_model(folder, obj_id, info[obj_id], names.get(obj_id, f"obj_{obj_id:06d}"))
    return models


def _load_model(folder: Path, obj_id: int, info: dict, name: str) -> ObjectModel:
    path = folder / model_filename(obj_id)
    if not path.is_file():
        raise ValueError(f"mesh {path} of object {obj_id} is missing")
    mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    vertices = np.asarray(mesh.vertices, dtype=np.float64) / MM
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        raise ValueError(f"mesh {path} has no triangles")
    geometry = mesh_info(vertices * MM)
    bbox_min = np.array([info.get(f"min_{a}", geometry[f"min_{a}"]) for a in "xyz"], dtype=np.float64) / MM
    bbox_size = np.array([info.get(f"size_{a}", geometry[f"size_{a}"]) for a in "xyz"], dtype=np.float64) / MM
    discrete = []
    for i, flat in enumerate(info.get("symmetries_discrete", [])):
        T = np.asarray(flat, dtype=np.float64)
        if T.size != 16:
            raise ValueError(f"object {obj_id}: symmetries_discrete[{i}] must have 16 numbers, got {T.size}")
        T = T.reshape(4, 4).copy()
        T[:3, 3] /= MM
        discrete.append(T)
    continuous = []
    for i, sym in enumerate(info.get("symmetries_continuous", [])):
        if "axis" not in sym or "offset" not in sym:
            raise ValueError(f"object {obj_id}: symmetries_continuous[{i}] needs 'axis' and 'offset'")
        axis = np.asarray(sym["axis"], dtype=np.float64)
        if axis.shape != (3,) or np.linalg.norm(axis) == 0:
            raise ValueError(f"object {obj_id}: symmetries_continuous[{i}].axis must be a non-zero 3-vector")
        continuous.append(ContinuousSymmetry(axis=axis / np.linalg.norm(axis),
                                             offset=np.asarray(sym["offset"], dtype=np.float64) / MM))
    return ObjectModel(
        obj_id=obj_id,
        name=name,
        vertices=vertices,
        faces=faces,
        diameter=float(info["diameter"]) / MM,
        bbox_min=bbox_min,
        bbox_size=bbox_size,
        symmetries_discrete=np.stack(discrete) if discrete else np.zeros((0, 4, 4)),
        symmetries_continuous=tuple(continuous),
        symmetric_declared=bool(info["symmetric_bop_toolkit"]) if "symmetric_bop_toolkit" in info else None,
    )


def make_object(
    obj_id: int,
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    symmetries_discrete: np.ndarray | None = None,
    symmetries_continuous: tuple[ContinuousSymmetry, ...] = (),
) -> ObjectModel:
    """An ObjectModel whose diameter and bounding box are measured from vertices (V, 3) m."""
    vertices = np.asarray(vertices, dtype=np.float64)
    info = mesh_info(vertices * MM)
    return ObjectModel(
        obj_id=obj_id,
        name=name,
        vertices=vertices,
        faces=np.asarray(faces, dtype=np.int64),
        diameter=info["diameter"] / MM,
        bbox_min=np.array([info[f"min_{a}"] for a in "xyz"]) / MM,
        bbox_size=np.array([info[f"size_{a}"] for a in "xyz"]) / MM,
        symmetries_discrete=np.zeros((0, 4, 4)) if symmetries_discrete is None else np.asarray(symmetries_discrete),
        symmetries_continuous=symmetries_continuous,
    )


def save_models(folder: Path | str, objects: Iterable[ObjectModel]) -> None:
    """Write a BOP models folder: obj_XXXXXX.ply (binary, mm), models_info.json, models_names.json."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    info: dict[str, dict] = {}
    names: dict[str, str] = {}
    for obj in sorted(objects, key=lambda o: o.obj_id):
        write_ply(folder / model_filename(obj.obj_id), obj.vertices * MM, obj.faces)
        entry: dict = {"diameter": obj.diameter * MM}
        for axis, name in enumerate("xyz"):
            entry[f"min_{name}"] = float(obj.bbox_min[axis] * MM)
            entry[f"size_{name}"] = float(obj.bbox_size[axis] * MM)
        if len(obj.symmetries_discrete):
            flats = []
            for T in obj.symmetries_discrete:
                T_mm = np.array(T, dtype=np.float64)
                T_mm[:3, 3] *= MM
                flats.append([float(x) for x in T_mm.reshape(-1)])
            entry["symmetries_discrete"] = flats
        if obj.symmetries_continuous:
            entry["symmetries_continuous"] = [
                {"axis": [float(x) for x in s.axis], "offset": [float(x * MM) for x in s.offset]}
                for s in obj.symmetries_continuous
            ]
        info[str(obj.obj_id)] = entry
        names[str(obj.obj_id)] = obj.name
    (folder / MODELS_INFO).write_text(write_json_text(info))
    (folder / MODELS_NAMES).write_text(write_json_text(names))


def write_ply(path: Path | str, vertices_mm: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY with x, y, z, nx, ny, nz (float32) and vertex_indices, as BOP's."""
    vertices_mm = np.asarray(vertices_mm, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    normals = _vertex_normals(vertices_mm, faces)
    vertex_rec = np.empty(len(vertices_mm), dtype=[(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")])
    for i, k in enumerate("xyz"):
        vertex_rec[k] = vertices_mm[:, i]
        vertex_rec["n" + k] = normals[:, i]
    face_rec = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["v"] = faces
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices_mm)}\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
        + f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertex_rec.tobytes())
        fh.write(face_rec.tobytes())


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals (zero for unreferenced vertices)."""
    v = vertices[faces]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # length = 2 x area: area weighting
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], cross)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def _axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix about a unit axis."""
    x, y, z = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)
