"""Rebuild assets/objects/ (a BOP models folder) from meshes that ship in pybullet 3.2.7.

Run from the repository root:  pip install 'particlepose[assets]' && python tools/build_objects.py
Nothing at run time needs this script or pybullet: the folder it writes is committed.

Per object: load the OBJ, merge vertices that differ only in texture coordinates, turn it Z-up,
scale it to a real-world size, move the origin to the bounding-box centre, split long edges
until no edge exceeds MAX_EDGE_M (so face centroids sample the surface evenly), and, for the
meshes that are unions of overlapping convex parts, drop the faces never seen from outside.
Declared symmetries are checked against the geometry before anything is written.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data.depth_render import PosedMesh, render  # noqa: E402
from model.data.objects import ContinuousSymmetry, ObjectModel, make_object, save_models, surface_samples  # noqa: E402
from model.data.pointcloud import CameraIntrinsics  # noqa: E402
from model.data.scene import look_at  # noqa: E402

MAX_EDGE_M = 0.005
# Views and image size of the hidden-face test: 5 mm faces span ~30 px at this focal length.
VISIBILITY_VIEWS = 400
VISIBILITY_SIZE = 768
SYMMETRY_TOLERANCE_M = 0.0015

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
X_AXIS_TO_Z = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def rotation(axis: str, degrees: float) -> np.ndarray:
    """4x4 rotation about a model axis."""
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(math.radians(degrees), {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis])[:3, :3]
    return T


@dataclass(frozen=True)
class Spec:
    """How one object is made. size_m: its longest bounding-box side after scaling."""

    obj_id: int
    name: str
    source: str  # path inside pybullet_data
    to_z_up: np.ndarray  # 3x3 applied to the source vertices
    size_m: float
    licence: str  # key into LICENCES in LICENSES.md
    remove_hidden: bool = False
    discrete: tuple[np.ndarray, ...] = ()
    continuous_z: bool = False


D4 = tuple(rotation("z", a) for a in (90, 180, 270)) + tuple(
    rotation("z", a) @ rotation("x", 180) for a in (0, 90, 180, 270)
)
D2 = (rotation("z", 180), rotation("x", 180), rotation("y", 180))

SPECS = (
    Spec(1, "duck", "duck.obj", Y_UP_TO_Z_UP, 0.105, "SCEA"),
    Spec(2, "teddy", "teddy2_VHACD_CHs.obj", Y_UP_TO_Z_UP, 0.15, "zlib", remove_hidden=True),
    Spec(3, "mug", "objects/mug.obj", np.eye(3), 0.122, "zlib", remove_hidden=True),
    Spec(4, "bunny", "bunny.obj", np.eye(3), 0.15, "zlib"),
    Spec(5, "torus", "torus/torus_textured.obj", Y_UP_TO_Z_UP, 0.15, "zlib",
         discrete=(rotation("x", 180),), continuous_z=True),
    Spec(6, "block", "toys/cube.obj", np.eye(3), 0.087, "zlib", discrete=D4),
    Spec(7, "oval_cylinder", "toys/cylinder.obj", X_AXIS_TO_Z, 0.116, "zlib", discrete=D2),
    Spec(8, "wedge", "toys/prism.obj", Y_UP_TO_Z_UP, 0.118, "zlib", discrete=(rotation("z", 180),)),
    Spec(9, "blob343", "random_urdfs/343/343.obj", np.eye(3), 0.12, "zlib", remove_hidden=True),
    Spec(10, "blob945", "random_urdfs/945/945.obj", np.eye(3), 0.12, "zlib", remove_hidden=True),
)


def load_source(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of an OBJ, with seams from texture coordinates merged away."""
    loaded = trimesh.load(path, force="mesh", process=False)
    mesh = trimesh.Trimesh(loaded.vertices, loaded.faces, process=False)
    mesh.merge_vertices(digits_vertex=6)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_winding_consistent:
        raise ValueError(f"{path}: triangle winding is inconsistent")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def split_long_edges(vertices: np.ndarray, faces: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Split every edge longer than max_edge at its midpoint until none is left.

    A split edge gets one shared midpoint, and each face is re-triangulated by how many of its
    edges were split, so the mesh stays conforming (no T-junctions) and keeps its winding.
    """
    for _ in range(64):
        n_faces = len(faces)
        edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # edge k = (v_k, v_k+1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        length = np.linalg.norm(vertices[unique[:, 0]] - vertices[unique[:, 1]], axis=1)
        long = length > max_edge
        if not long.any():
            return vertices, faces
        mid_ids = np.full(len(unique), -1)
        mid_ids[long] = len(vertices) + np.arange(long.sum())
        vertices = np.concatenate([vertices, vertices[unique[long]].mean(axis=1)])
        marked = long[inverse].reshape(n_faces, 3)
        mids = mid_ids[inverse].reshape(n_faces, 3)
        count = marked.sum(axis=1)
        # Rotate each face so that its pattern sits at canonical edges: one split -> edge 0;
        # two splits -> edges 0 and 1 (the unsplit one is edge 2).
        shift = np.zeros(n_faces, dtype=np.int64)
        shift[count == 1] = np.argmax(marked[count == 1], axis=1)
        shift[count == 2] = (np.argmin(marked[count == 2], axis=1) + 1) % 3
        order = (np.arange(3) + shift[:, None]) % 3
        v = np.take_along_axis(faces, order, axis=1)
        m = np.take_along_axis(mids, order, axis=1)
        out = [faces[count == 0]]
        one = count == 1
        out += [np.stack([v[one, 0], m[one, 0], v[one, 2]], 1), np.stack([m[one, 0], v[one, 1], v[one, 2]], 1)]
        two = count == 2
        v0, v1, v2, m01, m12 = v[two, 0], v[two, 1], v[two, 2], m[two, 0], m[two, 1]
        out.append(np.stack([m01, v1, m12], 1))
        short_diag = (np.linalg.norm(vertices[v0] - vertices[m12], axis=1)
                      < np.linalg.norm(vertices[m01] - vertices[v2], axis=1))
        out += [np.stack([v0, m01, m12], 1)[short_diag], np.stack([v0, m12, v2], 1)[short_diag],
                np.stack([v0, m01, v2], 1)[~short_diag], np.stack([m01, m12, v2], 1)[~short_diag]]
        three = count == 3
        a, b, c, mab, mbc, mca = v[three, 0], v[three, 1], v[three, 2], m[three, 0], m[three, 1], m[three, 2]
        out += [np.stack(t, 1) for t in ((a, mab, mca), (mab, b, mbc), (mca, mbc, c), (mab, mbc, mca))]
        faces = np.concatenate(out)
    raise ValueError(f"edges still longer than {max_edge} m after 64 rounds of splitting")


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def visible_faces(vertices: np.ndarray, faces: np.ndarray, views: int = VISIBILITY_VIEWS,
                  size: int = VISIBILITY_SIZE) -> np.ndarray:
    """(F,) bool: faces that are the nearest surface at some pixel of ``views`` views of ``size`` px."""
    radius = np.linalg.norm(vertices, axis=1).max()
    distance = 4.0 * radius
    focal = 0.45 * size * distance / radius
    camera = CameraIntrinsics(focal, focal, size / 2, size / 2, size, size)
    seen = np.zeros(len(faces), dtype=bool)
    for direction in fibonacci_directions(views):
        R, t = look_at(distance * direction, np.zeros(3))
        view = render([PosedMesh.from_pose(vertices, faces, R, t)], camera)
        seen[view.face[view.face >= 0]] = True
    return seen


def check_symmetries(obj: ObjectModel, rng: np.random.Generator) -> float:
    """Largest distance (m) from a symmetry-mapped surface sample to the surface; raises if too far."""
    dense = surface_samples(obj, 200_000, rng)
    tree = cKDTree(dense)
    probe = surface_samples(obj, 5_000, rng)
    transforms = list(obj.symmetries_discrete)
    for _ in obj.symmetries_continuous:
        for angle in rng.uniform(0.0, 2.0 * math.pi, 8):
            transforms.append(rotation("z", math.degrees(angle)))
    worst = 0.0
    for T in transforms:
        mapped = probe @ T[:3, :3].T + T[:3, 3]
        worst = max(worst, float(np.percentile(tree.query(mapped)[0], 99)))
    if worst > SYMMETRY_TOLERANCE_M:
        raise ValueError(f"{obj.name}: declared symmetry is off by {worst * 1000:.2f} mm")
    return worst


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, size_m: float, remove_hidden: bool,
                 views: int = VISIBILITY_VIEWS, size: int = VISIBILITY_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Scale to a longest side of ``size_m``, centre the bounding box, split long edges and, for
    unions of overlapping parts, drop the faces no view of ``views`` at ``size`` px sees."""
    vertices = vertices * (size_m / np.ptp(vertices, axis=0).max())
    vertices = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0
    vertices, faces = split_long_edges(vertices, faces, MAX_EDGE_M)
    if remove_hidden:
        faces = faces[visible_faces(vertices, faces, views, size)]
        used = np.unique(faces)
        remap = np.full(len(vertices), -1)
        remap[used] = np.arange(len(used))
        vertices, faces = vertices[used], remap[faces]
        # The bounding box can shrink when hidden parts go, so centre it again.
        vertices = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0
    return vertices, faces


def build(spec: Spec, data_root: Path, rng: np.random.Generator) -> ObjectModel:
    vertices, faces = load_source(data_root / spec.source)
    vertices, faces = prepare_mesh(vertices @ spec.to_z_up.T, faces, spec.size_m, spec.remove_hidden)
    continuous = (ContinuousSymmetry(axis=np.array([0.0, 0.0, 1.0]), offset=np.zeros(3)),) if spec.continuous_z else ()
    discrete = np.stack(spec.discrete) if spec.discrete else None
    obj = make_object(spec.obj_id, spec.name, vertices, faces, discrete, continuous)
    if obj.symmetric:
        check_symmetries(obj, rng)
    return obj


def write_readme(folder: Path, objects: list[ObjectModel]) -> None:
    rows = []
    for obj, spec in zip(objects, SPECS):
        sizes = " x ".join(f"{s * 100:.1f}" for s in obj.bbox_size)
        if obj.symmetries_continuous:
            symmetry = f"continuous about z + {len(obj.symmetries_discrete)} discrete"
        elif len(obj.symmetries_discrete):
            symmetry = f"{len(obj.symmetries_discrete)} discrete"
        else:
            symmetry = "none"
        rows.append(f"| {obj.obj_id} | {obj.name} | {spec.source} | {sizes} | {obj.diameter * 1000:.1f} | "
                    f"{len(obj.faces)} | {symmetry} | {spec.licence} |")
    text = (
        "# Bundled objects\n\n"
        "A BOP models folder (`obj_XXXXXX.ply` in mm, origin at the bounding-box centre, Z up;\n"
        "`models_info.json`; `models_names.json` maps ids to names). Written by\n"
        "`tools/build_objects.py` from pybullet 3.2.7's `pybullet_data`; sources and licences are in\n"
        "`LICENSES.md`. Edges are at most 5 mm long, so face centroids sample the surface evenly.\n\n"
        "| id | name | source in pybullet_data | size x y z (cm) | diameter (mm) | faces | symmetry | licence |\n"
        "|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    (folder / "README.md").write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "assets" / "objects")
    args = parser.parse_args(argv)
    import pybullet_data  # only this script needs pybullet

    data_root = Path(pybullet_data.getDataPath())
    rng = np.random.default_rng(0)
    objects = []
    for spec in SPECS:
        obj = build(spec, data_root, rng)
        print(f"{obj.obj_id:2d} {obj.name:14s} faces {len(obj.faces):6d} size {np.round(obj.bbox_size * 100, 1)} cm")
        objects.append(obj)
    save_models(args.out, objects)
    write_readme(args.out, objects)
    return 0


if __name__ == "__main__":
    sys.exit(main())
