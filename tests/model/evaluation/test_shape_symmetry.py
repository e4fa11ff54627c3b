import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from model.data.objects import make_object
from model.evaluation.pose_errors import add
from model.evaluation.shape_symmetry import closure, errors_up_to, shape_symmetries, turn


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
