import numpy as np
import torch
from scipy.spatial import cKDTree

from model.inference.residual import diameter, distance_field, residual
from model.se3 import so3_exp


def sphere(n: int, radius: float, seed: int = 0) -> torch.Tensor:
    p = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))
    return p / p.norm(dim=1, keepdim=True) * radius


def test_the_field_gives_the_capped_nearest_point_distance():
    model = sphere(2000, 0.05)
    field = distance_field(model)
    assert abs(field.cap - 0.1 * diameter(model)) < 1e-9 and abs(diameter(model) - 0.1) < 2e-3
    scene = torch.randn(400, 3, generator=torch.Generator().manual_seed(1)) * 0.04
    exact = np.minimum(cKDTree(model.numpy()).query(scene.numpy())[0], field.cap)
    got = residual(field, scene[None], torch.eye(3)[None], torch.zeros(1, 3))
    assert abs(float(got) - exact.mean()) < 0.02 * exact.mean()


def test_points_beyond_the_grid_count_as_the_cap():
    field = distance_field(sphere(500, 0.05))
    far = torch.full((1, 10, 3), 5.0)
    torch.testing.assert_close(residual(field, far, torch.eye(3)[None], torch.zeros(1, 3)),
                               torch.tensor([field.cap]))


def test_the_residual_follows_the_pose_and_ranks_the_true_pose_first():
    gen = torch.Generator().manual_seed(2)
    # An elongated object, so that a wrong rotation leaves observed points unexplained.
    model = sphere(3000, 0.05) * torch.tensor([1.0, 0.4, 0.2])
    field = distance_field(model)
    R_true, t_true = so3_exp(torch.tensor([[0.3, -0.5, 0.8]])), torch.tensor([[0.01, -0.02, 0.6]])
    scene = (model[:600] @ R_true[0].T + t_true) + 0.001 * torch.randn(600, 3, generator=gen)
    R = torch.cat([R_true, so3_exp(torch.tensor([[0.3, -0.5, 0.8 + 1.2]])), so3_exp(torch.tensor([[2.0, 0.0, 0.0]]))])
    t = t_true.expand(3, 3)
    r = residual(field, scene, R, t)
    assert float(r[0]) < 0.003 and int(r.argmin()) == 0 and (r[1:] > 3 * r[0]).all()


def test_each_object_gets_one_distance_field_and_one_table_however_many_requests(tiny_model, box_object, box_scene,
                                                                                  monkeypatch, tmp_path):
    from model.inference import objects as object_store
    from model.inference.estimator import PoseEstimator
    from model.inference.types import EstimationRequest, InferenceParams
    from model.inference.latent_cache import LatentCacheConfig

    built = []
    monkeypatch.setattr(object_store, "distance_field", lambda points: built.append(1) or distance_field(points))
    est = PoseEstimator(tiny_model, latent_cache=LatentCacheConfig(directions=64, cache_dir=tmp_path))
    est.prepare(box_object)
    params = InferenceParams(particles=3, steps=4, seed=1)
    est.estimate_batch([EstimationRequest(box_scene, box_object, params)] * 2)
    est.estimate(EstimationRequest(box_scene, box_object, params))
    assert len(built) == 1 and len(est.objects.tables) == 1


def test_the_compiled_lookup_on_a_cpu_interpolates_as_grid_sample():
    from model.inference.residual import grid_sampled, surface_distances
    from model.se3 import random_rotation

    gen = torch.Generator().manual_seed(3)
    model = sphere(1500, 0.05) * torch.tensor([1.0, 0.6, 0.3])
    field = distance_field(model)
    R, t = random_rotation(6, gen), 0.01 * torch.randn(6, 3, generator=gen)
    # Points on, near and far from the posed surfaces: inside the grid and beyond it.
    near = model[torch.randint(0, 1500, (300,), generator=gen)] @ R[0].T + t[0]
    scene = torch.cat([near + 0.003 * torch.randn(300, 3, generator=gen), 0.08 * torch.randn(200, 3, generator=gen)])
    got = surface_distances(field, scene, R, t)  # shared (N, 3)
    want = grid_sampled(field, scene, R, t)
    assert got.shape == (6, 500) and got.dtype == torch.float32
    assert 0.1 < float((want == field.cap).float().mean()) < 0.9  # both kinds of point are there
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    per_pose = scene[None] + 0.002 * torch.randn(6, 500, 3, generator=gen)  # (P, N, 3)
    torch.testing.assert_close(surface_distances(field, per_pose, R, t), grid_sampled(field, per_pose, R, t),
                               atol=1e-6, rtol=0)
