"""model.inference.modes: ranked particles grouped into modes up to the object's symmetries, modes flagged
indistinguishable by their fit, and the engine's EstimationResult.modes."""
import math
from dataclasses import fields, replace

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from model.network.config import tiny
from model.data.objects import ContinuousSymmetry, make_object
from model.data.shape_symmetry import NearSymmetries
from model.data.pointcloud import CameraIntrinsics
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.inference.modes import (Mode, ModeConfig, ModeShape, find_modes, first_modes, group, indistinguishable,
                                   twin_pairs)
from model.network.score_model import ScoreModel
from model.inference.verify import DepthView

CONFIG = ModeConfig()
TOL = ModeConfig(residual=0.02, violation=0.02)  # for hand-made fits, whatever the defaults
PLAIN = ModeShape(centre=np.zeros(3), diameter=0.1, rotations=np.eye(3)[None])  # no symmetry
FIT = ModeConfig(near_symmetric_only=False)  # any two modes that fit alike are flagged
CAMERA = CameraIntrinsics(fx=143.1, fy=143.4, cx=81.3, cy=60.5, width=160, height=120)


def turn(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def some_rotation(seed: int = 0) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


def members(modes: list[Mode]) -> list[tuple[int, ...]]:
    return [m.members for m in modes]


def box_model(symmetries: list[np.ndarray] = (), offset=(0.0, 0.0, 0.0)):
    """A 10×6×4 cm box (centred on ``offset``) as an ObjectModel, with discrete symmetries given as
    3×3 rotations about its centre."""
    mesh = trimesh.creation.box((0.10, 0.06, 0.04))
    offset = np.asarray(offset, dtype=float)
    T = np.zeros((len(symmetries), 4, 4))
    for i, S in enumerate(symmetries):
        T[i, :3, :3], T[i, :3, 3], T[i, 3, 3] = S, offset - S @ offset, 1.0
    return make_object(1, "box", np.asarray(mesh.vertices) + offset, np.asarray(mesh.faces), T)


# ------------------------------------------------------------------------------------ grouping


def test_particles_a_few_degrees_and_millimetres_apart_form_one_mode():
    R0, t0 = some_rotation(1), np.array([0.01, -0.02, 0.7])
    R = np.stack([R0, R0 @ turn("z", 3), R0 @ turn("x", -4), turn("y", 5) @ R0])
    t = t0 + np.array([[0, 0, 0], [0.002, 0, 0], [0, -0.003, 0], [0, 0, 0.004]])
    modes = find_modes(R, t, np.full(4, 2e-3), None, PLAIN)
    assert members(modes) == [(0, 1, 2, 3)] and modes[0].support == 4


def test_a_half_turn_is_a_mode_of_its_own_unless_the_shape_lists_it_as_a_symmetry():
    R0, t = some_rotation(2), np.tile([0.0, 0.0, 0.7], (4, 1))
    half = turn("z", 180)
    R = np.stack([R0, R0 @ half, R0 @ turn("z", 4), R0 @ half @ turn("x", 3)])
    residual = np.full(4, 2e-3)
    assert members(find_modes(R, t, residual, None, PLAIN)) == [(0, 2), (1, 3)]
    symmetric = ModeShape(PLAIN.centre, PLAIN.diameter, np.stack([np.eye(3), half]))
    assert members(find_modes(R, t, residual, None, symmetric)) == [(0, 1, 2, 3)]
    # The same from a mesh whose models_info lists the half turn (about its centre, off the origin).
    box = box_model([half], offset=(0.02, -0.01, 0.005))
    shape = ModeShape.of(box)
    assert len(shape.rotations) == 2
    t_half = t + (R0 @ (shape.centre - half @ shape.centre))  # H @ T with T's translation
    R_box = np.stack([R0, R0 @ half])
    assert members(find_modes(R_box, np.stack([t[0], t_half[0]]), residual[:2], None, shape)) == [(0, 1)]
    # A half turn the shape does not list stays a mode of its own.
    other = turn("x", 180)
    t_other = t[0] + R0 @ (shape.centre - other @ shape.centre)
    assert members(find_modes(np.stack([R0, R0 @ other]), np.stack([t[0], t_other]), residual[:2], None,
                              shape)) == [(0,), (1,)]


def test_a_translation_beyond_the_tolerance_between_centres_splits():
    reach = CONFIG.translation * PLAIN.diameter
    R = np.tile(some_rotation(3), (3, 1, 1))
    t = np.array([[0, 0, 0.7], [0.9 * reach, 0, 0.7], [0, 1.1 * reach, 0.7]])
    assert members(find_modes(R, t, np.full(3, 2e-3), None, PLAIN)) == [(0, 1), (2,)]
    # The tolerance is in diameters: a twice as large object takes the third particle in.
    large = ModeShape(PLAIN.centre, 2 * PLAIN.diameter, PLAIN.rotations)
    assert members(find_modes(R, t, np.full(3, 2e-3), None, large)) == [(0, 1, 2)]


def test_the_centres_are_compared_not_the_origins_of_the_object_frame():
    # A 10° turn about the frame's origin, well within rotation_deg, moves a centre 30 cm away by
    # 2 × 0.3 × sin 5° ≈ 5 cm, five times the translation tolerance.
    R, t = np.stack([np.eye(3), turn("z", 10)]), np.tile([0.0, 0.0, 0.7], (2, 1))
    assert members(find_modes(R, t, np.full(2, 2e-3), None, PLAIN)) == [(0, 1)]
    far = ModeShape(np.array([0.3, 0.0, 0.0]), PLAIN.diameter, PLAIN.rotations)
    assert members(find_modes(R, t, np.full(2, 2e-3), None, far)) == [(0,), (1,)]


def test_a_particle_joins_within_the_tolerance_of_the_seed_not_of_another_member():
    R = np.stack([turn("z", a) for a in (0, 10, 20, 28)])  # 10° apart in turn, 20° from the seed
    t = np.tile([0.0, 0.0, 0.7], (4, 1))
    assert members(find_modes(R, t, np.full(4, 2e-3), None, PLAIN)) == [(0, 1), (2, 3)]


def rotation_gap_deg(Ra, Rb, rotations) -> float:
    return min(np.degrees(Rotation.from_matrix(Ra.T @ Rb @ S).magnitude()) for S in rotations)


def centre_gap(Ra, ta, Rb, tb, centre) -> float:
    return float(np.linalg.norm((Ra @ centre + ta) - (Rb @ centre + tb)))


@pytest.mark.parametrize("seed", [0, 1])
def test_modes_partition_the_particles_in_rank_order_best_first(seed):
    """Particles scattered about five poses (one a half turn of another), in random rank order:
    every particle is in exactly one mode, each mode's members ascend from its seed, the seeds
    ascend, every member is within both tolerances of its seed, and none is within them of an
    earlier mode's seed (which would have taken it)."""
    rng = np.random.default_rng(seed)
    shape = ModeShape(np.array([0.01, 0.0, -0.02]), 0.12, np.stack([np.eye(3), turn("x", 180)]))
    centres = [some_rotation(10 * seed + k) for k in range(4)]
    centres.append(centres[0] @ turn("x", 180))
    which = rng.integers(0, len(centres), size=40)
    noise = Rotation.from_rotvec(rng.normal(scale=math.radians(5), size=(40, 3))).as_matrix()
    R = np.stack([centres[k] for k in which]) @ noise
    t = np.array([0.0, 0.0, 0.7]) + rng.normal(scale=0.004, size=(40, 3))
    modes = find_modes(R, t, rng.uniform(1e-3, 3e-3, 40), None, shape)
    everyone = sorted(i for m in modes for i in m.members)
    assert everyone == list(range(40))
    assert modes[0].members[0] == 0
    seeds = [m.members[0] for m in modes]
    assert seeds == sorted(seeds) and 1 < len(modes) < 40
    for k, m in enumerate(modes):
        assert list(m.members) == sorted(m.members)
        for i in m.members:
            assert rotation_gap_deg(R[m.members[0]], R[i], shape.rotations) <= CONFIG.rotation_deg + 1e-6
            assert centre_gap(R[m.members[0]], t[m.members[0]], R[i], t[i], shape.centre) <= (
                CONFIG.translation * shape.diameter + 1e-9)
            for earlier in seeds[:k]:
                assert (rotation_gap_deg(R[earlier], R[i], shape.rotations) > CONFIG.rotation_deg
                        or centre_gap(R[earlier], t[earlier], R[i], t[i], shape.centre)
                        > CONFIG.translation * shape.diameter)
    assert group(R, t, shape) == [m.members for m in modes]


def test_a_single_particle_is_a_single_mode():
    modes = find_modes(np.eye(3)[None], np.zeros((1, 3)), np.array([1e-3]), np.array([0.0]), PLAIN)
    assert modes == [Mode((0,), ())]


# --------------------------------------------------------------------------------- the shapes


def cylinder(offset=(0.0, 0.0, 0.0), symmetric: bool = True):
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=48)
    offset = np.asarray(offset, dtype=float)
    sym = (ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), offset),) if symmetric else ()
    return make_object(3, "cylinder", np.asarray(mesh.vertices) + offset, np.asarray(mesh.faces),
                       symmetries_continuous=sym)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.02, -0.01, 0.005)])
def test_a_continuous_symmetry_groups_turns_by_any_angle_about_its_axis(offset):
    obj = cylinder(offset)
    shape = ModeShape.of(obj)
    np.testing.assert_allclose(shape.centre, offset, atol=1e-9)
    np.testing.assert_allclose(shape.rotations[0], np.eye(3))
    R0, t0 = some_rotation(4), np.array([0.0, 0.05, 0.8])
    o = np.asarray(offset)
    # Angles off the sampled ones too (the sampling's spacing is 7.5° at the default tolerance).
    angles = [0.0, 37.0, 101.3, 180.0, 3.7, 259.0, 333.3, 123.75]
    R = np.stack([R0 @ turn("z", a) for a in angles])
    t = np.stack([t0 + R0 @ (o - turn("z", a) @ o) for a in angles])  # turned about the axis through o
    residual = np.full(len(angles), 2e-3)
    assert members(find_modes(R, t, residual, None, shape)) == [tuple(range(len(angles)))]
    # Without the symmetry (declared or near) every turn by more than rotation_deg is a mode of its own; 3.7° is not.
    plain = ModeShape.of(cylinder(offset, symmetric=False), NearSymmetries.none())
    assert len(plain.rotations) == 1
    assert members(find_modes(R, t, residual, None, plain)) == [(0, 4), (1,), (2,), (3,), (5,), (6,), (7,)]
    # A turn across the axis is no symmetry of it.
    across = np.stack([R0, R0 @ turn("x", 90)])
    t_across = np.stack([t0, t0 + R0 @ (o - turn("x", 90) @ o)])
    assert members(find_modes(across, t_across, residual[:2], None, shape)) == [(0,), (1,)]


def test_mode_shape_of_a_mesh_and_of_points():
    half = turn("z", 180)
    box = box_model([half, turn("x", 180)], offset=(0.03, 0.0, -0.01))
    shape = ModeShape.of(box)
    np.testing.assert_allclose(shape.centre, [0.03, 0.0, -0.01], atol=1e-9)  # the surface's centroid
    assert shape.diameter == pytest.approx(box.diameter) == pytest.approx(math.sqrt(0.1**2 + 0.06**2 + 0.04**2))
    assert shape.rotations.shape == (3, 3, 3)
    np.testing.assert_allclose(shape.rotations[0], np.eye(3))
    np.testing.assert_allclose(shape.rotations[1:], [half, turn("x", 180)], atol=1e-12)
    points = np.random.default_rng(0).uniform([-0.05, -0.03, -0.02], [0.05, 0.03, 0.02], size=(500, 3))
    of_points = ModeShape.of_points(points)
    np.testing.assert_allclose(of_points.centre, points.mean(0))
    assert of_points.diameter == pytest.approx(np.linalg.norm(points.max(0) - points.min(0)))
    np.testing.assert_array_equal(of_points.rotations, np.eye(3)[None])


# ---------------------------------------------------------------------------- indistinguishable


def test_modes_within_both_tolerances_are_indistinguishable_both_ways():
    r = 2e-3
    residual = np.array([r, r * (1 + 0.5 * CONFIG.residual), r * (1 + 3 * CONFIG.residual)])
    violation = np.array([0.10, 0.10 + 0.5 * CONFIG.violation, 0.10])
    same = indistinguishable(residual, violation)
    assert same.dtype == bool and same.shape == (3, 3)
    assert same[0, 1] and same[1, 0]
    assert not same[0, 2] and not same[2, 0]  # a residual clearly worse
    assert not same[1, 2] and not same[2, 1]
    assert not same.diagonal().any()
    np.testing.assert_array_equal(same, same.T)


def test_the_residual_tolerance_is_a_share_of_the_smaller_residual():
    tol = CONFIG.residual
    # |a - b| = 0.9 tol × min(a, b): within; 1.1 tol × min: not, whichever comes first.
    for small in (1e-3, 5e-3):
        assert indistinguishable(np.array([small, small * (1 + 0.9 * tol)]), None)[0, 1]
        assert not indistinguishable(np.array([small * (1 + 1.1 * tol), small]), None)[0, 1]
    # The smaller, not the larger: 1.0 and 1.6 differ by 0.6, more than half of 1.0, less than half of 1.6.
    assert not indistinguishable(np.array([1.0, 1.6]), None, ModeConfig(residual=0.5)).any()
    assert indistinguishable(np.array([1.0, 1.4]), None, ModeConfig(residual=0.5))[0, 1]


def test_a_violation_gap_above_the_tolerance_tells_modes_apart_and_none_ignores_violations():
    residual = np.array([2e-3, 2e-3])
    assert indistinguishable(residual, np.array([0.0, 0.9 * CONFIG.violation]))[0, 1]
    far = np.array([0.0, 1.5 * CONFIG.violation])
    assert not indistinguishable(residual, far)[0, 1] and not indistinguishable(residual, far)[1, 0]
    assert indistinguishable(residual, None)[0, 1] and indistinguishable(residual, None)[1, 0]


def test_the_tolerances_of_the_config_are_the_ones_applied():
    residual, violation = np.array([2e-3, 2.2e-3]), np.array([0.0, 0.1])  # 10% and 0.1 apart
    assert not indistinguishable(residual, violation, TOL)[0, 1]
    assert not indistinguishable(residual, violation, ModeConfig(residual=0.2, violation=0.02))[0, 1]
    assert not indistinguishable(residual, violation, ModeConfig(residual=0.02, violation=0.2))[0, 1]
    assert indistinguishable(residual, violation, ModeConfig(residual=0.2, violation=0.2))[0, 1]


def test_find_modes_flags_modes_by_their_seeds_fit_and_indexes_the_modes():
    half = turn("z", 180)
    R = np.stack([np.eye(3), half, turn("z", 2), half @ turn("z", 2), turn("x", 90)])
    t = np.tile([0.0, 0.0, 0.7], (5, 1))
    # Seeds 0, 1 and 4 (modes 0, 1, 2); the members 2 and 3 fit far worse, which is not what counts.
    residual = np.array([2e-3, 2.01e-3, 9e-3, 9e-3, 2.02e-3])
    violation = np.array([0.0, 0.01, 0.5, 0.5, 0.3])
    fit_only = replace(TOL, near_symmetric_only=False)
    modes = find_modes(R, t, residual, violation, PLAIN, fit_only)
    assert members(modes) == [(0, 2), (1, 3), (4,)]
    assert [m.indistinguishable_from for m in modes] == [(1,), (0,), ()]
    without = find_modes(R, t, residual, None, PLAIN, fit_only)
    assert [m.indistinguishable_from for m in without] == [(1, 2), (0, 2), (0, 1)]
    # By default a flag also needs a near-symmetry between the two: none for a plain shape; the
    # half turn about z for one that has it, which relates modes 0 and 1 only.
    assert [m.indistinguishable_from for m in find_modes(R, t, residual, None, PLAIN, TOL)] == [(), (), ()]
    twin = replace(PLAIN, twins=np.diag([-1.0, -1.0, 1.0, 1.0])[None])
    assert [m.indistinguishable_from for m in find_modes(R, t, residual, None, twin, TOL)] == [(1,), (0,), ()]


def test_twin_pairs_meet_a_near_symmetry_about_the_shapes_centre_within_the_mode_tolerances():
    centre = np.array([0.02, 0.0, 0.0])
    T = np.eye(4)
    T[:3, :3] = turn("x", 180)
    T[:3, 3] = centre - turn("x", 180) @ centre  # the half turn about x through the centre
    shape = ModeShape(centre, 0.1, np.eye(3)[None], twins=T[None])
    R0, t0 = some_rotation(3), np.array([0.0, 0.1, 0.8])
    R = np.stack([R0, R0 @ T[:3, :3] @ turn("z", 10), R0 @ T[:3, :3] @ turn("z", 20), R0 @ turn("y", 90)])
    t = np.stack([t0, t0 + R0 @ T[:3, 3], t0 + R0 @ T[:3, 3], t0])
    pairs = twin_pairs(R, t, shape)
    # 10° off the twin is within 15°, 20° is not; a quarter turn about y is no twin.
    assert pairs.tolist() == [[False, True, False, False], [True, False, False, False],
                              [False, False, False, False], [False, False, False, False]]
    # The twin's pose placed elsewhere (its centre 0.02 m off, beyond 0.1 diameters) is no twin.
    moved = t.copy()
    moved[1] += [0.02, 0.0, 0.0]
    assert not twin_pairs(R, moved, shape)[0, 1]


# ------------------------------------------------------------------------------------- config


@pytest.mark.parametrize("name", [f.name for f in fields(ModeConfig)])
@pytest.mark.parametrize("value", [0, 0.0, -1.0, float("nan"), float("inf"), -float("inf")])
def test_mode_config_refuses_a_tolerance_that_is_not_finite_and_positive_naming_it(name, value):
    with pytest.raises(ValueError, match=rf"modes\.{name}\b"):
        ModeConfig(**{name: value})


def test_mode_config_takes_positive_tolerances():
    c = ModeConfig(rotation_deg=5, translation=0.5, residual=1e-3, violation=1.0)
    assert (c.rotation_deg, c.translation, c.residual, c.violation) == (5, 0.5, 1e-3, 1.0)


# ---------------------------------------------------------------------------------------- first


def three_alike() -> list[Mode]:
    """Three modes, each indistinguishable from the other two."""
    R = np.stack([np.eye(3), turn("z", 90), turn("z", 2), turn("z", 180)])
    modes = find_modes(R, np.tile([0.0, 0.0, 0.7], (4, 1)), np.full(4, 2e-3), None, PLAIN, FIT)
    assert members(modes) == [(0, 2), (1,), (3,)]
    assert [m.indistinguishable_from for m in modes] == [(1, 2), (0, 2), (0, 1)]
    return modes


def test_first_keeps_all_modes_for_zero_or_more_than_there_are():
    modes = three_alike()
    assert first_modes(modes, 0) == modes
    assert first_modes(modes, 3) == modes
    assert first_modes(modes, 10) == modes


def test_first_drops_the_indistinguishable_indices_past_the_modes_kept():
    modes = three_alike()
    # left_out counts the indistinguishable modes cut, so that a caller knows the set is larger.
    assert first_modes(modes, 1) == [Mode((0, 2), (), left_out=2)]
    assert first_modes(modes, 2) == [Mode((0, 2), (1,), left_out=1), Mode((1,), (0,), left_out=1)]
    assert [m.indistinguishable_from for m in modes] == [(1, 2), (0, 2), (0, 1)]  # the input is left alone


# ------------------------------------------------------------------------------------- engine


@pytest.fixture(scope="module")
def engine():
    """The tiny model without ICP (grouping does not depend on it), with the default depth check;
    one estimator for the module, so that its object fields are built once."""
    torch.manual_seed(0)
    return PoseEstimator(ScoreModel(tiny()), refine=None)


@pytest.fixture(scope="module")
def view():
    depth = np.zeros((CAMERA.height, CAMERA.width), np.float32)
    depth[40:80, 60:100] = 0.7
    return DepthView(depth, CAMERA)


def request(scene, obj, view=None, **params):
    return EstimationRequest(scene, obj, InferenceParams(**{"particles": 10, "steps": 3, "seed": 1, **params}),
                             view=view)


@pytest.fixture(scope="module")
def estimated(engine, view):
    """One sampler run for two requests of the same particles: every hypothesis, and only the best
    one."""
    mesh = trimesh.creation.box((0.10, 0.06, 0.04))  # conftest's box_object and box_scene
    points, faces = trimesh.sample.sample_surface(mesh, 600, seed=0)
    obj = ObjectCloud(points.astype(np.float32), mesh.face_normals[faces].astype(np.float32))
    scene = obj.points[obj.normals[:, 2] < 0] + np.array([0.01, -0.02, 0.7], dtype=np.float32)
    whole, one = engine.estimate_batch([request(scene, obj, view), request(scene, obj, view, num_hypotheses=1)])
    return obj, whole, one


def test_the_engines_modes_are_find_modes_of_every_ranked_particle(engine, estimated):
    obj, result, _ = estimated
    hyps = result.hypotheses
    assert len(hyps) == 10
    violation = np.array([h.free_space_violation for h in hyps])
    assert np.isfinite(violation).all()  # checked against the depth: the violations are part of the flags
    expected = find_modes(np.stack([h.R for h in hyps]), np.stack([h.t for h in hyps]),
                          np.array([h.fit_residual for h in hyps]), violation,
                          ModeShape.of_points(obj.points), engine.modes)
    assert len(result.modes) == len(expected) > 1
    for got, want in zip(result.modes, expected):
        assert got.hypothesis is hyps[want.members[0]]
        assert got.support == want.support
        assert got.indistinguishable_from == want.indistinguishable_from
    assert sum(m.support for m in result.modes) == len(hyps)
    best = result.modes[0].hypothesis
    assert best.rank == 1
    np.testing.assert_array_equal(best.R, hyps[0].R)
    np.testing.assert_array_equal(best.t, hyps[0].t)
    for k, m in enumerate(result.modes):
        assert k not in m.indistinguishable_from
        assert all(k in result.modes[j].indistinguishable_from for j in m.indistinguishable_from)
    ranks = [m.hypothesis.rank for m in result.modes]
    assert ranks == sorted(ranks)


def test_modes_cover_every_particle_when_the_hypotheses_are_cut_and_first_modes_cuts_the_modes(estimated):
    _, whole, one = estimated
    assert len(one.hypotheses) == 1
    assert sum(m.support for m in one.modes) == 10  # from all the particles, not the one returned
    np.testing.assert_array_equal(one.modes[0].hypothesis.R, one.hypotheses[0].R)
    np.testing.assert_array_equal(one.modes[0].hypothesis.t, one.hypotheses[0].t)
    # The same particles as the whole request's (one batch, one seed), so the same modes.
    assert [m.support for m in one.modes] == [m.support for m in whole.modes]
    for a, b in zip(one.modes, whole.modes):
        np.testing.assert_allclose(a.hypothesis.R, b.hypothesis.R, atol=1e-5)
        np.testing.assert_allclose(a.hypothesis.t, b.hypothesis.t, atol=1e-5)
    assert len(whole.modes) > 1
    # What a response that asks for one mode keeps (server.servicer): the first, flagged alone.
    cut = first_modes(whole.modes, 1)
    assert len(cut) == 1 and len(whole.hypotheses) == 10
    assert cut[0].support == whole.modes[0].support
    assert cut[0].indistinguishable_from == ()
    np.testing.assert_allclose(cut[0].hypothesis.R, whole.modes[0].hypothesis.R, atol=1e-5)


def test_the_engine_groups_by_its_config_and_the_objects_shape(tiny_model, box_object, box_scene):
    # Tolerances that take any rotation in: the shape's size alone decides.
    loose = PoseEstimator(tiny_model, refine=None, verify=None, modes=ModeConfig(rotation_deg=180.0))
    huge = ObjectCloud(box_object.points, box_object.normals, shape=ModeShape(np.zeros(3), 1e3, np.eye(3)[None]))
    tiny_shape = ObjectCloud(box_object.points, box_object.normals,
                             shape=ModeShape(np.zeros(3), 1e-9, np.eye(3)[None]))
    together, apart = loose.estimate_batch([request(box_scene, huge, particles=6),
                                            request(box_scene, tiny_shape, particles=6)])
    assert [m.support for m in together.modes] == [6]
    assert [m.support for m in apart.modes] == [1] * 6


def test_object_cloud_of_a_model_carries_its_shape():
    half = turn("z", 180)
    box = box_model([half], offset=(0.01, 0.0, 0.0))
    cloud = ObjectCloud.of(box, 300)
    expected = ModeShape.of(box)
    assert cloud.shape is not None
    np.testing.assert_allclose(cloud.shape.centre, expected.centre)
    assert cloud.shape.diameter == expected.diameter
    np.testing.assert_allclose(cloud.shape.rotations, expected.rotations)
    assert ObjectCloud(cloud.points, cloud.normals).shape is None
