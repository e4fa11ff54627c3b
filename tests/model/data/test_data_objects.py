"""The bundled models folder, models_info.json, PLY round trip and object clouds."""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.data.depth_render import PosedMesh, render

from model.data.objects import (
    MODELS_INFO,
    load_models,
    make_object,
    object_cloud,
    surface_samples,
    read_models_info,
    save_models,
    symmetry_transformations,
)
from model.data.pointcloud import CameraIntrinsics
from model.data.scene import look_at

ASSETS = Path(__file__).resolve().parents[3] / "assets" / "objects"
BOP_GEOMETRY_FIELDS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


@pytest.fixture(scope="module")
def models():
    return load_models(ASSETS)


def surface_points(obj, count, rng):
    """Area-uniform random points on the mesh surface (count, 3)."""
    tri = obj.vertices[obj.faces]
    face = rng.choice(len(obj.faces), size=count, p=obj.face_areas / obj.face_areas.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    return ((1 - r1)[:, None] * tri[face, 0] + (r1 * (1 - r2))[:, None] * tri[face, 1]
            + (r1 * r2)[:, None] * tri[face, 2])


def test_bundled_folder_is_a_linemod_sized_bop_models_folder(models):
    assert 8 <= len(models) <= 13
    info = json.loads((ASSETS / MODELS_INFO).read_text())
    assert sorted(int(k) for k in info) == sorted(models)
    for obj_id, obj in models.items():
        entry = info[str(obj_id)]
        assert all(name in entry for name in BOP_GEOMETRY_FIELDS)
        ply = ASSETS / f"obj_{obj_id:06d}.ply"
        assert ply.stat().st_size < 1.5e6
        # mm in the file, the bounding-box centre at the origin, Linemod-like 8-25 cm.
        v_mm = obj.vertices * 1000.0
        lo, hi = v_mm.min(axis=0), v_mm.max(axis=0)
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-3)
        np.testing.assert_allclose([entry["min_x"], entry["min_y"], entry["min_z"]], lo, atol=1e-3)
        np.testing.assert_allclose([entry["size_x"], entry["size_y"], entry["size_z"]], hi - lo, atol=1e-3)
        assert 80.0 <= (hi - lo).max() <= 250.0, obj.name
        assert obj.diameter == pytest.approx(entry["diameter"] / 1000.0)
        assert obj.name and not obj.name.startswith("obj_")
    assert sum(p.stat().st_size for p in ASSETS.iterdir()) < 6e6
    licences = (ASSETS / "LICENSES.md").read_text()
    assert "zlib" in licences and "SCEA Shared Source License" in licences


def test_meshes_have_short_edges_and_outward_normals(models):
    for obj in models.values():
        v = obj.vertices[obj.faces]
        edges = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2)
        assert edges.max() <= 0.005 + 1e-6, obj.name
        # Outward winding: face normals point away from the centre on average (area-weighted).
        outward = np.einsum("fk,fk->f", obj.face_normals, obj.face_centroids - obj.face_centroids.mean(axis=0))
        assert (outward * obj.face_areas).sum() > 0, obj.name


def test_no_view_sees_inside_a_mesh(models):
    """From outside, the nearest surface always shows its front (outward) side: no holes, no
    inner faces, consistent winding."""
    cam = CameraIntrinsics(300.0, 300.0, 79.5, 59.5, 160, 120)
    rng = np.random.default_rng(5)
    for obj in models.values():
        for direction in Rotation.random(6, random_state=rng).apply([0.0, 0.0, 1.0]):
            R, t = look_at(0.5 * direction, np.zeros(3))
            view = render([PosedMesh.from_pose(obj.vertices, obj.faces, R, t)], cam)
            rows, cols = np.nonzero(view.face >= 0)
            rays = np.stack([(cols - cam.cx) / cam.fx, (rows - cam.cy) / cam.fy, np.ones(len(rows))], axis=1)
            normals = obj.face_normals[view.face[rows, cols]] @ R.T
            assert len(rows) > 500 and ((normals * rays).sum(axis=1) > 0).mean() < 1e-3, obj.name


def test_diameter_is_the_largest_vertex_distance(models):
    obj = models[min(models)]
    sample = obj.vertices[np.random.default_rng(0).choice(len(obj.vertices), 2000, replace=False)]
    pairwise = np.linalg.norm(sample[:, None] - sample[None], axis=-1).max()
    assert pairwise <= obj.diameter + 1e-9
    assert obj.diameter <= np.linalg.norm(obj.bbox_size) + 1e-9


def test_symmetric_objects_carry_their_symmetries(models):
    by_name = {m.name: m for m in models.values()}
    assert sum(m.symmetric for m in models.values()) >= 2
    torus = by_name["torus"]
    assert len(torus.symmetries_continuous) == 1
    np.testing.assert_allclose(torus.symmetries_continuous[0].axis, [0, 0, 1])
    assert len(by_name["block"].symmetries_discrete) == 7  # the square cuboid's D4 group less identity
    assert not by_name["duck"].symmetric and not by_name["teddy"].symmetric
    info = read_models_info(ASSETS / MODELS_INFO)
    for obj_id, obj in models.items():
        has_fields = "symmetries_discrete" in info[obj_id] or "symmetries_continuous" in info[obj_id]
        assert has_fields == obj.symmetric
    # Each symmetry maps the surface onto itself.
    rng = np.random.default_rng(1)
    for obj in (m for m in models.values() if m.symmetric):
        tree = cKDTree(surface_points(obj, 100_000, rng))
        probe = surface_points(obj, 1000, rng)
        transforms = symmetry_transformations(obj, max_step=0.05)
        for T in transforms[rng.choice(len(transforms), size=min(10, len(transforms)), replace=False)]:
            distance = tree.query(probe @ T[:3, :3].T + T[:3, 3])[0]
            assert np.percentile(distance, 95) < 0.002, obj.name


def test_symmetry_transformations_combine_discrete_and_continuous(models):
    torus = next(m for m in models.values() if m.name == "torus")
    transforms = symmetry_transformations(torus, max_step=0.1)
    steps = int(np.ceil(np.pi / 0.1))
    assert transforms.shape == ((1 + len(torus.symmetries_discrete)) * steps, 4, 4)
    np.testing.assert_array_equal(transforms[0], np.eye(4))
    for T in transforms:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_models_folder_round_trip(tmp_path, models):
    rng = np.random.default_rng(2)
    originals = [models[i] for i in sorted(models)[:3]] + [
        make_object(99, "tetra", rng.normal(size=(4, 3)) * 0.05, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    ]
    save_models(tmp_path, originals)
    loaded = load_models(tmp_path)
    assert sorted(loaded) == sorted(o.obj_id for o in originals)
    for original in originals:
        copy = loaded[original.obj_id]
        assert copy.name == original.name
        np.testing.assert_allclose(copy.vertices, original.vertices, atol=1e-6)  # float32 mm in the PLY
        np.testing.assert_array_equal(copy.faces, original.faces)
        assert copy.diameter == pytest.approx(original.diameter)
        np.testing.assert_allclose(copy.symmetries_discrete, original.symmetries_discrete, atol=1e-12)
        assert len(copy.symmetries_continuous) == len(original.symmetries_continuous)
    header = (tmp_path / "obj_000099.ply").read_bytes().split(b"end_header")[0].decode()
    assert "binary_little_endian" in header and "vertex_indices" in header and "property float nx" in header


def test_load_models_names_the_bad_field(tmp_path, models):
    save_models(tmp_path, [models[min(models)]])
    info = json.loads((tmp_path / MODELS_INFO).read_text())
    entry = next(iter(info.values()))
    entry["symmetries_discrete"] = [[1.0] * 15]
    (tmp_path / MODELS_INFO).write_text(json.dumps(info))
    with pytest.raises(ValueError, match="symmetries_discrete"):
        load_models(tmp_path)
    del entry["symmetries_discrete"], entry["diameter"]
    (tmp_path / MODELS_INFO).write_text(json.dumps(info))
    with pytest.raises(ValueError, match="diameter"):
        load_models(tmp_path)


def test_object_cloud_uses_face_centroids_and_normals(models):
    obj = models[min(models)]
    points, normals = object_cloud(obj, 1024, np.random.default_rng(0))
    assert points.shape == normals.shape == (1024, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    index = cKDTree(obj.face_centroids).query(points)[1]
    np.testing.assert_allclose(points, obj.face_centroids[index], atol=1e-12)
    np.testing.assert_allclose(normals, obj.face_normals[index], atol=1e-12)
    assert len(np.unique(index)) == 1024  # without replacement
    # Every face when there are as many as asked for; rng None is deterministic.
    everything, _ = object_cloud(obj, len(obj.faces))
    np.testing.assert_array_equal(everything, obj.face_centroids)
    np.testing.assert_array_equal(object_cloud(obj, 500)[0], object_cloud(obj, 500)[0])


def test_a_coarse_mesh_gets_points_all_over_its_surface_not_its_few_centroids():
    import trimesh

    from model.inference.types import ObjectCloud

    box = trimesh.creation.box((0.06, 0.04, 0.03))  # 12 faces, as a CAD export gives
    obj = make_object(1, "box", box.vertices, box.faces)
    points, normals = object_cloud(obj, 1024)
    assert points.shape == normals.shape == (1024, 3)
    # On the surface, each with the normal of the side it lies on.
    half = np.array([0.03, 0.02, 0.015])
    assert (np.abs(points) <= half + 1e-12).all()
    side = np.abs(np.abs(points) - half) < 1e-12  # (M, 3): the coordinate at the box's bound
    assert side.any(axis=1).all()
    np.testing.assert_allclose(normals[side], np.sign(points[side]), atol=1e-9)
    np.testing.assert_allclose(np.abs(normals).sum(axis=1), 1.0, atol=1e-9)
    # No point of the surface is far from the cloud: 12 centroids would leave the corners 3.6 cm off.
    dense = surface_samples(obj, 20000, np.random.default_rng(1))
    assert cKDTree(points).query(dense)[0].max() < 0.006
    np.testing.assert_array_equal(object_cloud(obj, 1024)[0], points)
    # Its latent tables are keyed apart from those of the centroid clouds cached before.
    assert ObjectCloud.of(obj, 1024).source.endswith("/surface")
    assert not ObjectCloud.of(obj, 12).source.endswith("/surface")


def test_object_cloud_draws_faces_by_area():
    # Two triangles, one with 9x the area of the other: drawing one face should pick it ~90%.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 3, 1]], dtype=float) * 0.01
    obj = make_object(1, "pair", v, np.array([[0, 1, 2], [3, 4, 5]]))
    rng = np.random.default_rng(0)
    picks = [object_cloud(obj, 1, rng)[0][0, 2] > 0.005 for _ in range(2000)]
    assert 0.87 < np.mean(picks) < 0.93
