import numpy as np
import pytest
import torch
import trimesh

from model.data.depth_render import Plane, PosedMesh, render
from model.data.pointcloud import CameraIntrinsics, backproject
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.se3 import so3_exp
from model.inference.selection import verified
from model.inference.verify import DepthView, VerifyConfig, free_space_violation

K = CameraIntrinsics(fx=143.1, fy=143.4, cx=81.3, cy=60.5, width=160, height=120)
R0 = so3_exp(torch.tensor([[0.3, -0.5, 0.2]]))[0].numpy().astype(np.float64)
T0 = np.array([0.0, 0.0, 0.7])


@pytest.fixture(scope="module")
def box():
    """A 10×6×4 cm box: its mesh and surface samples with normals (object frame, metres)."""
    mesh = trimesh.creation.box((0.10, 0.06, 0.04))
    points, faces = trimesh.sample.sample_surface(mesh, 1500, seed=0)
    return mesh, torch.as_tensor(points, dtype=torch.float32), torch.as_tensor(mesh.face_normals[faces],
                                                                               dtype=torch.float32)


@pytest.fixture(scope="module")
def scene(box):
    """Depth of the box at (R0, T0) before a wall at 1 m, a slab in front hiding its left half."""
    mesh, _, _ = box
    slab = trimesh.creation.box((0.20, 0.30, 0.02))
    meshes = [PosedMesh.from_pose(mesh.vertices, mesh.faces, R0, T0),
              PosedMesh.from_pose(slab.vertices, slab.faces, np.eye(3), np.array([-0.10, 0.0, 0.5]))]
    wall = Plane(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0]), 5.0)
    rendering = render(meshes, K, plane=wall)
    return rendering.depth, rendering.visible_mask(0)


def violation(box, depth, t: np.ndarray) -> float:
    _, points, normals = box
    R = torch.as_tensor(R0, dtype=torch.float32)[None]
    return float(free_space_violation(points, normals, R, torch.as_tensor(t, dtype=torch.float32)[None],
                                      torch.as_tensor(depth), K, 0.01)[0])


def test_the_true_pose_is_consistent_with_the_depth_despite_the_occluder(box, scene):
    depth, mask = scene
    assert mask.sum() > 50  # the right half of the box is seen
    assert violation(box, depth, T0) < 0.08  # silhouette-edge pixels only, at this low resolution


def test_a_pose_in_front_of_the_seen_surface_or_out_in_free_space_is_contradicted(box, scene):
    depth, _ = scene
    assert violation(box, depth, T0 + [0.0, 0.0, -0.05]) > 0.4  # its seen half (the slab still hides the rest)
    assert violation(box, depth, T0 + [0.12, 0.0, 0.0]) > 0.5  # to the right, where the wall is seen


def test_a_pose_hidden_behind_what_is_seen_is_not_contradicted(box, scene):
    depth, _ = scene
    assert violation(box, depth, T0 + [0.0, 0.0, 0.08]) < 0.08  # behind its own seen surface
    assert violation(box, depth, T0 + [-0.12, 0.0, 0.0]) < 0.08  # to the left, behind the slab


def test_bad_settings_and_mismatched_images_are_refused():
    with pytest.raises(ValueError, match="margin_m"):
        VerifyConfig(margin_m=0.0)
    with pytest.raises(ValueError, match="weight"):
        VerifyConfig(weight=-1.0)
    with pytest.raises(ValueError, match="depth view"):
        DepthView(np.zeros((K.width, K.height), np.float32), K)


def test_the_engine_ranks_by_the_verified_key_when_the_request_has_its_depth(tiny_model, box, scene):
    mesh, points, normals = box
    depth, mask = scene
    obj = ObjectCloud(points.numpy(), normals.numpy())
    cloud = backproject(depth, mask, K)
    params = InferenceParams(particles=8, steps=6, seed=4, selection="score")
    estimator = PoseEstimator(tiny_model, refine=None, verify=VerifyConfig(weight=50.0))
    checked = estimator.estimate(EstimationRequest(cloud, obj, params, view=DepthView(depth, K)))
    plain = estimator.estimate(EstimationRequest(cloud, obj, params))
    f = np.array([h.free_space_violation for h in checked.hypotheses])
    assert ((f >= 0) & (f <= 1)).all() and f.max() > 0  # an untrained model's poses are often contradicted
    keys = [verified(h.score_key, h.free_space_violation, 50.0) for h in checked.hypotheses]
    assert keys == sorted(keys)
    np.testing.assert_allclose([h.rank_key for h in checked.hypotheses], keys, rtol=1e-6)
    # The same particles either way (one seed): the depth only reorders them.
    assert {h.particle: h.score_key for h in checked.hypotheses} == {h.particle: h.score_key for h in plain.hypotheses}
    assert all(h.free_space_violation is None for h in plain.hypotheses)
    assert [h.score_key for h in plain.hypotheses] == sorted(h.score_key for h in plain.hypotheses)


def test_the_check_of_several_objects_in_one_padded_batch_equals_each_alone(box, scene):
    """The objects of one frame are checked in one call, each particle against its own cloud
    padded to the largest with its padding marked invalid: the same fractions as one call each."""
    from model.inference.objects import padded_clouds

    _, points, normals = box
    depth, _ = scene
    clouds = [(points, normals), (points[:700] * 1.3, normals[:700])]
    R = torch.as_tensor(R0, dtype=torch.float32).expand(4, 3, 3)
    t = torch.tensor([[0.0, 0.0, 0.7], [0.03, 0.0, 0.65], [0.0, 0.02, 0.8], [-0.02, 0.0, 0.75]])
    d = torch.as_tensor(depth)
    alone = torch.cat([free_space_violation(p, n, R[2 * i:2 * i + 2], t[2 * i:2 * i + 2], d, K, 0.01)
                       for i, (p, n) in enumerate(clouds)])
    padded, padded_normals, valid = padded_clouds(clouds)
    groups = torch.tensor([0, 0, 1, 1])
    batched = free_space_violation(padded[groups], padded_normals[groups], R, t, d, K, 0.01, valid=valid[groups])
    torch.testing.assert_close(batched, alone)
    assert alone.max() > 0  # the check sees something to count
    # Without the mask, the second object's repeated points would count twice.
    unmasked = free_space_violation(padded[groups], padded_normals[groups], R, t, d, K, 0.01)
    assert torch.equal(unmasked[:2], alone[:2])
