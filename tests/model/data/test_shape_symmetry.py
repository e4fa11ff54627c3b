import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from model.data.objects import make_object
from model.evaluation.pose_errors import add
from model.data.shape_symmetry import (NearSymmetries, NearSymmetryConfig, about_axis, cached_near_symmetries, closure,
                                       errors_up_to, near_symmetries, near_symmetries_or_none, near_symmetry_file,
                                       shape_symmetries, turn)


def box_mesh(x: float, y: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A cuboid's vertices and faces, centred on the origin, sides in metres."""
    mesh = trimesh.creation.box((x, y, z))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def angles(transforms: np.ndarray) -> list[int]:
    return sorted(round(np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude())) for T in transforms)


def test_a_cuboid_has_its_three_half_turns_and_a_square_prism_its_quarter_turns():
    box = make_object(1, "box", *box_mesh(0.10, 0.06, 0.03))
    assert angles(shape_symmetries(box)) == [180, 180, 180]
    prism = make_object(2, "prism", *box_mesh(0.10, 0.05, 0.05))
    # D4 about the long axis: two quarter turns, the half turn, and the four half turns across it.
    assert angles(shape_symmetries(prism)) == [90, 90, 180, 180, 180, 180, 180]


def test_a_cuboid_with_a_block_on_one_end_keeps_only_the_turn_about_its_long_axis():
    v, f = box_mesh(0.10, 0.06, 0.03)
    stub_v, stub_f = box_mesh(0.02, 0.02, 0.02)
    v = np.concatenate([v, stub_v + [0.06, 0.0, 0.0]])  # on the +x end, centred on the x axis
    box = make_object(1, "tagged", v, np.concatenate([f, stub_f + 8]))
    found = shape_symmetries(box)
    assert len(found) == 1
    axis = Rotation.from_matrix(found[0][:3, :3]).as_rotvec()
    assert abs(abs(axis[0]) - np.pi) < 1e-6  # 180° about x


def test_the_turns_of_an_off_centre_box_turn_about_its_centre():
    v, f = box_mesh(0.10, 0.06, 0.03)
    box = make_object(1, "box", v + [0.2, -0.1, 0.05], f)
    for T in shape_symmetries(box):
        moved = box.vertices @ T[:3, :3].T + T[:3, 3]
        assert np.allclose(np.sort(moved, axis=0), np.sort(box.vertices, axis=0), atol=1e-9)


def test_closure_builds_the_group_of_its_generators():
    c = np.zeros(3)
    group = closure([turn(np.array([1.0, 0, 0]), np.pi, c), turn(np.array([0, 1.0, 0]), np.pi, c)])
    assert len(group) == 4 and np.allclose(group[0], np.eye(4))  # Klein four: the third turn is their product
    assert any(np.allclose(G[:3, :3], np.diag([-1.0, -1.0, 1.0])) for G in group)


def test_an_estimate_turned_by_a_symmetry_has_no_error_up_to_it_and_a_large_add():
    box = make_object(1, "box", *box_mesh(0.10, 0.06, 0.03))
    symmetries = shape_symmetries(box)
    R_g, t_g = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix(), np.array([0.05, 0.0, 0.7])
    T = symmetries[0]
    R_e, t_e = R_g @ T[:3, :3], R_g @ T[:3, 3] + t_g  # the pose H @ T
    off = np.array([0.004, 0.0, 0.0])
    R_all, t_all = np.stack([R_e, R_e]), np.stack([t_e, t_e + off])
    errs = errors_up_to(R_all, t_all, R_g, t_g, box.vertices, symmetries)
    assert add(R_e, t_e, R_g, t_g, box.vertices) > 0.03
    assert errs[0] == pytest.approx(0.0, abs=1e-9) and errs[1] == pytest.approx(0.004, abs=1e-9)


# -------------------------------------------------------------------------------- near-symmetries


def cylinder(radius: float = 0.03, height: float = 0.1, sections: int = 64, offset=(0.0, 0.0, 0.0)):
    mesh = trimesh.creation.cylinder(radius, height, sections=sections)
    return make_object(3, "can", np.asarray(mesh.vertices) + offset, np.asarray(mesh.faces))


def test_a_can_has_a_free_axis_through_its_centre_and_one_turn_end_over_end():
    can = cylinder(offset=(0.01, -0.02, 0.03))
    near = near_symmetries(can)
    assert near.free_axis is not None
    assert abs(abs(near.free_axis.direction @ [0.0, 0.0, 1.0]) - 1.0) < 1e-6
    np.testing.assert_allclose(near.free_axis.point, [0.01, -0.02, 0.03], atol=1e-4)
    assert near.free_axis_displacement_mm <= near.tolerance_mm
    # Every turn about the axis moves the surface onto itself; the one listed turn flips the can.
    assert len(near.turns) == 1 and near.count == 2
    flip = near.turns[0]
    assert abs(np.degrees(Rotation.from_matrix(flip[:3, :3]).magnitude()) - 180) < 1e-6
    assert abs(flip[:3, :3] @ near.free_axis.direction @ near.free_axis.direction + 1) < 1e-6  # the axis reversed
    for T in near.free_axis.turns(30.0):
        assert about_axis(T, near.free_axis)
        np.testing.assert_allclose(T[:3, :3] @ near.free_axis.point + T[:3, 3], near.free_axis.point, atol=1e-9)


def test_a_box_shorter_by_a_millimetre_at_one_end_keeps_its_turns_within_the_tolerance_only():
    # A cuboid with one edge of its +x end pulled in by 1.5 mm: within 2 mm every half turn still
    # fits, within 0.05 mm not all of them do.
    v, f = box_mesh(0.10, 0.06, 0.04)
    v = v.copy()
    end = v[:, 0] > 0
    v[end & (v[:, 1] > 0), 0] -= 0.0015
    box = make_object(1, "bevelled", v, f)
    assert len(near_symmetries(box).turns) == 3
    strict = near_symmetries(box, NearSymmetryConfig(tolerance_mm=0.05))
    assert len(strict.turns) < 3 and strict.tolerance_mm == 0.05
    assert all(d <= 0.05 for d in strict.displacement_mm)


def test_a_mug_with_a_handle_has_no_free_axis():
    body = trimesh.creation.cylinder(0.04, 0.1, sections=64)
    handle = trimesh.creation.box((0.03, 0.01, 0.06))
    handle.apply_translation((0.055, 0.0, 0.0))
    mug = make_object(4, "mug", np.concatenate([body.vertices, handle.vertices]),
                      np.concatenate([body.faces, handle.faces + len(body.vertices)]))
    near = near_symmetries(mug)
    assert near.free_axis is None
    # Its mirror turn through the handle's plane stays: a half turn about the handle's axis.
    assert len(near.turns) <= 1


def test_near_symmetries_round_trip_through_json_and_the_cache(tmp_path, monkeypatch):
    can = cylinder()
    found = near_symmetries(can)
    again = NearSymmetries.from_json(json.loads(json.dumps(found.to_json())))
    np.testing.assert_allclose(again.turns, found.turns)
    np.testing.assert_allclose(again.free_axis.direction, found.free_axis.direction)
    assert again.displacement_mm == found.displacement_mm and again.tolerance_mm == found.tolerance_mm
    cached = cached_near_symmetries(can, (), tmp_path)
    path = near_symmetry_file(tmp_path, can)
    assert path.is_file() and path.parent.name == "symmetries"
    # A second read comes from the file, not from the mesh, from a read-only folder as well.
    monkeypatch.setattr("model.data.shape_symmetry.near_symmetries_or_none",
                        lambda *a, **k: pytest.fail("found again instead of read"))
    for read in (cached_near_symmetries(can, (), tmp_path), cached_near_symmetries(can, (tmp_path,))):
        np.testing.assert_allclose(read.turns, cached.turns)
    # Another tolerance is another file.
    assert near_symmetry_file(tmp_path, can, NearSymmetryConfig(tolerance_mm=1.0)) != path


def test_an_unreadable_cache_file_is_logged_and_found_again(tmp_path, caplog):
    can = cylinder()
    path = near_symmetry_file(tmp_path, can)
    path.parent.mkdir(parents=True)
    path.write_text("{not json")
    found = cached_near_symmetries(can, (), tmp_path)
    assert found.free_axis is not None and "unreadable" in caplog.text
    assert NearSymmetries.from_json(json.loads(path.read_text())).free_axis is not None  # rewritten


@pytest.mark.parametrize("name, vertices, faces", [
    ("flat", [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], [[0, 1, 2], [0, 2, 3]]),
    ("open", [[0, 0, 0], [0.1, 0, 0], [0, 0.05, 0], [0, 0, 0.07]], [[0, 1, 2], [0, 1, 3]]),
    ("non-manifold", [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0, 0, -0.1]],
     [[0, 1, 2], [0, 1, 3], [0, 1, 4]]),
])
def test_a_degenerate_mesh_gives_its_symmetries_or_none_without_raising(name, vertices, faces):
    obj = make_object(7, name, np.array(vertices, dtype=float), np.array(faces))
    near = near_symmetries_or_none(obj)
    assert len(near.turns) == len(near.displacement_mm)
    for T in near.turns:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_a_mesh_without_area_has_none_and_the_log_names_it(caplog):
    obj = make_object(8, "needle", np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0.0]]), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="needle"):
        near_symmetries(obj)
    near = near_symmetries_or_none(obj)
    assert near.count == 0 and "object 8 (needle)" in caplog.text


def test_near_symmetry_config_refuses_what_it_cannot_measure():
    with pytest.raises(ValueError, match="tolerance_mm"):
        NearSymmetryConfig(tolerance_mm=0.0)
    with pytest.raises(ValueError, match="family_step_deg"):
        NearSymmetryConfig(family_step_deg=0.0)


def test_a_cache_folder_that_cannot_be_written_is_logged_and_the_symmetries_found_all_the_same(tmp_path, caplog):
    blocked = tmp_path / "a-file"
    blocked.write_text("not a folder")
    found = cached_near_symmetries(cylinder(), (), blocked)
    assert found.free_axis is not None and "cannot be kept" in caplog.text
