import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from model.data.objects import make_object
from model.inference import twins
from model.inference.estimator import PoseEstimator
from model.inference.modes import twin_pairs
from model.inference.refine import RefineConfig
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud


def rot(axis: str, deg: float) -> torch.Tensor:
    return torch.tensor(Rotation.from_euler(axis, deg, degrees=True).as_matrix(), dtype=torch.float32)


HALF_Z = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))[None]  # a half turn about z through the origin
CUBE = torch.tensor([[x, y, z] for x in (-0.1, 0.1) for y in (-0.05, 0.05) for z in (-0.02, 0.02)])


def test_posed_composes_the_turn_on_the_object_side():
    R, t = rot("x", 30), torch.tensor([0.1, 0.2, 1.0])
    T = torch.eye(4)
    T[:3, :3] = rot("y", 90)
    T[:3, 3] = torch.tensor([0.01, 0.0, -0.02])
    R_c, t_c = twins.posed(R, t, T[None])
    p = torch.tensor([0.3, -0.1, 0.05])
    # (H T) p = H (T p)
    torch.testing.assert_close(R_c[0] @ p + t_c[0], R @ (T[:3, :3] @ p + T[:3, 3]) + t)


def plan_of(R, fit_order, seeds, T=HALF_Z):
    return twins.plan(R, torch.zeros(len(R), 3), [fit_order], [seeds], [T], [CUBE], 15.0)


def test_a_twin_takes_the_place_of_the_worst_ranked_particle_and_never_of_a_turned_mode():
    R = torch.stack([rot("z", 0), rot("x", 90), rot("y", 90), rot("x", 45)])
    built = plan_of(R, [0, 2, 1, 3], [0])
    assert built.rows.tolist() == [3]  # the worst-ranked
    torch.testing.assert_close(built.R[0], rot("z", 180))
    # The worst-ranked particle turned is kept: the next worst gives way.
    assert plan_of(R, [0, 2, 1, 3], [3]).rows.tolist() == [1]


def test_a_twin_that_a_particle_is_already_is_not_built_again():
    R = torch.stack([rot("z", 0), rot("z", 183), rot("x", 90), rot("x", 45)])
    assert plan_of(R, [0, 1, 2, 3], [0]).rows.tolist() == []
    # Turned about z by 20°, the particle is no longer that twin.
    R[1] = rot("z", 200)
    assert plan_of(R, [0, 1, 2, 3], [0]).rows.tolist() == [3]


def test_a_worst_ranked_particle_that_is_a_twin_already_keeps_its_place():
    R = torch.stack([rot("z", 0), rot("x", 90), rot("z", 183), rot("x", 45)])
    T = torch.stack([torch.eye(4), torch.eye(4)])
    T[0, :3, :3], T[1, :3, :3] = rot("z", 180), rot("x", 180)
    # Row 2 ranks last but is the seed's half turn about z: the turn about x takes row 3 instead.
    built = plan_of(R, [0, 1, 3, 2], [0], T)
    assert built.rows.tolist() == [3] and built.seeds.tolist() == [0]
    torch.testing.assert_close(built.R[0], rot("x", 180))


def test_twins_take_at_most_half_the_particles_and_come_in_ascending_rows():
    R = torch.stack([rot("x", a) for a in (0, 40, 80, 120)])
    T = torch.stack([torch.eye(4)] * 3)
    for k, a in enumerate((60, 100, 140)):
        T[k, :3, :3] = rot("y", a)
    built = plan_of(R, [0, 1, 3, 2], [0], T)
    assert built.rows.tolist() == [2, 3]
    # Row 2 (the worst-ranked) took the first twin, row 3 the second.
    torch.testing.assert_close(built.R[0], rot("y", 60))
    torch.testing.assert_close(built.R[1], rot("y", 100))


@pytest.fixture
def cuboid():
    mesh = trimesh.creation.box((0.10, 0.06, 0.04))
    return ObjectCloud.of(make_object(1, "cuboid", np.asarray(mesh.vertices), np.asarray(mesh.faces)), 600)


def test_a_cuboid_has_three_twins_and_the_engine_returns_the_best_poses_twins_flagged(tiny_model, cuboid):
    assert len(cuboid.shape.twins) == 3  # its half turns: no symmetry is declared
    R = Rotation.from_euler("xyz", [25, -35, 10], degrees=True).as_matrix()
    t = np.array([0.02, -0.01, 0.7])
    posed = cuboid.points @ R.T + t
    facing = (cuboid.normals @ R.T * posed).sum(-1) < 0
    scene = posed[facing]
    # No half turns, whose turns about the principal axes are a cuboid's twins too: the twins alone.
    engine = PoseEstimator(tiny_model, verify=None, refine=RefineConfig(flips=0))
    result = engine.estimate(EstimationRequest(scene, cuboid, InferenceParams(particles=12, steps=5)))
    hyps = result.hypotheses
    for mode in result.modes[:2]:  # RefineConfig.twins: the first two modes are turned
        for T in cuboid.shape.twins:
            twin = mode.hypothesis.R @ T[:3, :3]
            gaps = [math.degrees(Rotation.from_matrix(h.R.T @ twin).magnitude()) for h in hyps]
            assert min(gaps) < 15.0, "a twin of a first mode is missing from the particles"
    # Each flagged mode is a twin of the mode it is flagged with.
    modes = result.modes
    seeds = np.stack([m.hypothesis.R for m in modes]), np.stack([m.hypothesis.t for m in modes])
    pairs = twin_pairs(*seeds, cuboid.shape, engine.modes)
    flagged = [(i, j) for i, m in enumerate(modes) for j in m.indistinguishable_from]
    assert flagged and all(pairs[i, j] for i, j in flagged)


def test_without_twins_the_engine_builds_none(tiny_model, cuboid, monkeypatch):
    calls = []
    monkeypatch.setattr(twins, "plan", lambda *a, **k: calls.append(1) or pytest.fail("twins built"))
    engine = PoseEstimator(tiny_model, verify=None, refine=RefineConfig(twins=0))
    scene = cuboid.points[cuboid.normals[:, 2] < 0] + np.array([0.0, 0.0, 0.7])
    engine.estimate(EstimationRequest(scene, cuboid, InferenceParams(particles=6, steps=3)))
    assert not calls


def test_refine_config_refuses_negative_twins():
    with pytest.raises(ValueError, match="twins"):
        RefineConfig(twins=-1)
    with pytest.raises(ValueError, match="twin_reach_deg"):
        RefineConfig(twin_reach_deg=0.0)
