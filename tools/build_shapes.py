"""Write the `generalist` bundle's training shapes: a BOP models folder of objects in no test set.

Run from the repository root:  pip install 'particlepose[assets]' && python tools/build_shapes.py --out DATA/shapes

Two families, half each:

- blobs: procedurally made meshes of pybullet_data's ``random_urdfs`` (zlib), drawn without
  repetition, never 343 or 945 (the bundled blob343 and blob945);
- primitives made here: boxes, cylinders, frustums, capsules, ellipsoids, bottles, bowls and
  unions of two boxes, with random proportions.

Sizes (longest side) are drawn from 0.05-0.25 m, the range of tabletop objects such as YCB's.
The meshes are prepared as ``tools/build_objects.py`` prepares the bundled ones (Z up, origin at
the bounding-box centre, edges at most 5 mm, faces never seen from outside dropped for unions of
parts), and every declared symmetry is checked against the geometry. The YCB-V meshes and the
bundled objects stay out, so that both measure the generalist zero-shot.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from build_objects import check_symmetries, load_source, prepare_mesh, rotation  # noqa: E402

from model.data.objects import ContinuousSymmetry, ObjectModel, make_object, save_models  # noqa: E402

# Fewer and smaller views than the bundled objects' hidden-face test: training shapes need no
# face in a deep crevice, and 400 views of 768 px took minutes a shape.
VISIBILITY_VIEWS, VISIBILITY_SIZE = 120, 384
SIZE_M = (0.05, 0.25)
BUNDLED_BLOBS = {343, 945}
SECTIONS = 64
Z_AXIS = (ContinuousSymmetry(axis=np.array([0.0, 0.0, 1.0]), offset=np.zeros(3)),)
D2 = np.stack([rotation("x", 180), rotation("y", 180), rotation("z", 180)])
FLIP = rotation("x", 180)[None]
PRIMITIVES = ("box", "cylinder", "frustum", "capsule", "ellipsoid", "bottle", "bowl", "two_boxes")


def _lathe(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    """A solid of revolution about z from ``(radius, z)`` points that start and end on the axis."""
    return trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=SECTIONS)


def primitive(kind: str, rng: np.random.Generator) -> tuple[trimesh.Trimesh, np.ndarray | None, tuple, bool]:
    """One random shape of ``kind``, longest side 1: ``(mesh, discrete symmetries, continuous
    symmetries, made of overlapping parts)``."""
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    if kind == "box":
        # Distinct sides, so that the declared D2 is the box's whole symmetry group.
        sides = np.sort(rng.uniform(0.15, 1.0, 3))
        while np.diff(sides).min() < 0.05:
            sides = np.sort(rng.uniform(0.15, 1.0, 3))
        return trimesh.creation.box(extents=sides / sides.max()), D2, (), False
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=u(0.1, 0.5), height=1.0, sections=SECTIONS), FLIP, Z_AXIS, False
    if kind == "frustum":
        r0, r1 = u(0.2, 0.5), u(0.05, 0.3)
        return _lathe([(0, -0.5), (r0, -0.5), (r1, 0.5), (0, 0.5)]), None, Z_AXIS, False
    if kind == "capsule":
        radius = u(0.1, 0.35)
        mesh = trimesh.creation.capsule(height=1.0 - 2 * radius, radius=radius, count=[SECTIONS, SECTIONS // 2])
        return mesh, FLIP, Z_AXIS, False
    if kind == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=4)
        radii = np.sort(rng.uniform(0.3, 1.0, 3)) + np.array([0.0, 0.05, 0.1])
        mesh.vertices = mesh.vertices * radii
        return mesh, D2, (), False
    if kind == "bottle":
        body, neck, shoulder = u(0.15, 0.3), u(0.04, 0.1), u(0.5, 0.75)
        profile = [(0, -0.5), (body, -0.5), (body, shoulder - 0.5), (neck, shoulder - 0.5 + u(0.1, 0.2)),
                   (neck, 0.5), (0, 0.5)]
        return _lathe(profile), None, Z_AXIS, False
    if kind == "bowl":
        # A thin-walled cup of revolution, as one closed profile: outside up, inside down.
        height, top, bottom, wall = u(0.3, 1.0), 0.5, u(0.2, 0.4), u(0.02, 0.05)
        profile = [(0, 0), (bottom, 0), (top, height), (top - wall, height), (bottom - wall, wall), (0, wall)]
        return _lathe(profile), None, Z_AXIS, False
    if kind == "two_boxes":
        a = trimesh.creation.box(extents=rng.uniform([0.2, 0.2, 0.6], [0.5, 0.5, 1.0]))
        b = trimesh.creation.box(extents=rng.uniform([0.15, 0.15, 0.3], [0.4, 0.4, 0.7]))
        b.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2 * rng.integers(0, 2), [1, 0, 0]))
        b.apply_translation(rng.uniform([0.1, -0.1, -0.3], [0.35, 0.1, 0.3]))
        mesh = trimesh.util.concatenate([a, b])
        return mesh, None, (), True
    raise ValueError(f"unknown primitive {kind!r}")


def prepare(obj_id: int, name: str, vertices: np.ndarray, faces: np.ndarray, size_m: float,
            discrete: np.ndarray | None, continuous: tuple, remove_hidden: bool) -> ObjectModel:
    vertices, faces = prepare_mesh(vertices, faces, size_m, remove_hidden, VISIBILITY_VIEWS, VISIBILITY_SIZE)
    return make_object(obj_id, name, vertices, faces, discrete, continuous)


def _report(obj: ObjectModel) -> None:
    print(f"{obj.obj_id:3d} {obj.name:14s} faces {len(obj.faces):6d} size {np.round(obj.bbox_size * 100, 1)} cm",
          flush=True)


def build_all(count: int, data_root: Path, seed: int) -> list[ObjectModel]:
    rng = np.random.default_rng(seed)
    blobs = [i for i in rng.permutation(1000) if int(i) not in BUNDLED_BLOBS][: count // 2]
    objects = []
    for n, blob in enumerate(blobs, start=1):
        vertices, faces = load_source(data_root / "random_urdfs" / f"{blob:03d}" / f"{blob:03d}.obj")
        objects.append(prepare(n, f"blob{blob:03d}", vertices, faces, rng.uniform(*SIZE_M), None, (), True))
        _report(objects[-1])
    for n in range(len(blobs) + 1, count + 1):
        kind = PRIMITIVES[(n - len(blobs) - 1) % len(PRIMITIVES)]
        mesh, discrete, continuous, parts = primitive(kind, rng)
        mesh.merge_vertices()
        obj = prepare(n, f"{kind}{n:03d}", np.asarray(mesh.vertices), np.asarray(mesh.faces),
                      rng.uniform(*SIZE_M), discrete, continuous, parts)
        if obj.symmetric:
            check_symmetries(obj, rng)
        objects.append(obj)
        _report(obj)
    return objects


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--count", type=int, default=96)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import pybullet_data  # only this script needs pybullet

    objects = build_all(args.count, Path(pybullet_data.getDataPath()), args.seed)
    save_models(args.out, objects)
    return 0


if __name__ == "__main__":
    sys.exit(main())
