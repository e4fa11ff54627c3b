"""The engine on a real CUDA device: skipped where torch sees none (CI, the development machines),
run by ``tools/gpu_check.sh`` on a GPU machine. The stand-in device of ``test_device_paths`` covers
the same code paths without one; these catch what only CUDA's own kernels can get wrong."""
import copy

import numpy as np
import pytest
import torch

from model.data.objects import load_models
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.evaluation.run import DEFAULT_CHECKPOINT
from model.inference.latent_cache import LatentCacheConfig
from model.inference.refine import RefineConfig, icp
from model.inference.nearest import FieldPack, nearest_field
from model.inference.render import facing_cosine
from model.se3 import random_rotation, rotation_angle, so3_exp
from server.inference import load_estimator

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
OBJECTS = DEFAULT_CHECKPOINT.parent.parent / "objects"


@pytest.mark.parametrize("match", ["lookup", "search"])
def test_icp_on_cuda_ends_where_it_ends_on_the_cpu(match):
    gen = torch.Generator().manual_seed(3)
    u = torch.nn.functional.normalize(torch.randn(1500, 3, generator=gen), dim=-1)
    axes = torch.tensor([0.10, 0.06, 0.03])
    points, normals = u * axes, torch.nn.functional.normalize(u / axes, dim=-1)
    R_true, t_true = random_rotation(1, gen), torch.tensor([[0.02, -0.01, 0.8]])
    posed, cos = facing_cosine(points, normals, R_true, t_true, torch.zeros(1, 3))
    scene = posed[0][cos[0] < 0][:256][None].expand(16, -1, -1)
    R = R_true @ so3_exp(0.1 * torch.randn(16, 3, generator=gen))
    t = t_true + 0.01 * torch.randn(16, 3, generator=gen)
    config = RefineConfig(match=match)
    which = torch.zeros(16, dtype=torch.long)
    field = nearest_field(points, normals)
    on_cpu = icp(scene, points, normals, R, t, torch.zeros(16, 3), config, (FieldPack.of([field]), which))
    cuda = torch.device("cuda")
    on_gpu = icp(scene.to(cuda), points.to(cuda), normals.to(cuda), R.to(cuda), t.to(cuda), torch.zeros(16, 3, device=cuda),
                 config, (FieldPack.of([field.to(cuda)]), which.to(cuda)))
    assert float(rotation_angle(on_gpu[0].cpu(), on_cpu[0]).max()) < 1e-3
    assert float((on_gpu[1].cpu() - on_cpu[1]).norm(dim=-1).max()) < 1e-4
    assert float(rotation_angle(on_gpu[0].cpu(), R_true.expand(16, 3, 3)).max()) < 0.01


def test_the_tiny_engine_on_cuda_ranks_as_on_the_cpu(tiny_model, box_object, box_scene, tmp_path):
    requests = [EstimationRequest(box_scene, box_object, InferenceParams(particles=8, steps=4, seed=s)) for s in (1, 2)]
    cache = LatentCacheConfig(directions=64, cache_dir=tmp_path)
    on_cpu = PoseEstimator(copy.deepcopy(tiny_model), latent_cache=cache).estimate_batch(requests)
    on_gpu = PoseEstimator(copy.deepcopy(tiny_model), device="cuda", latent_cache=cache).estimate_batch(requests)
    for a, b in zip(on_gpu, on_cpu, strict=True):
        # Other kernels round otherwise: the poses agree to what no metric sees, not bit for bit.
        np.testing.assert_allclose(a.best.t, b.best.t, atol=1e-3)
        np.testing.assert_allclose(a.best.R, b.best.R, atol=1e-2)


def test_the_shipped_model_finds_a_rendered_object_on_cuda(tmp_path):
    estimator, info = load_estimator(DEFAULT_CHECKPOINT, "cuda", bf16=False, latent_cache=LatentCacheConfig(cache_dir=tmp_path))
    assert info.device.startswith("cuda")
    mesh = load_models(OBJECTS, [1])[1]
    obj = ObjectCloud.of(mesh, estimator.config.cloud.object_points)
    scene = obj.points[obj.normals[:, 2] < 0] + np.array([0.0, 0.0, 0.6], dtype=np.float32)
    best = estimator.estimate(EstimationRequest(scene, obj, InferenceParams(seed=5))).best
    error = np.linalg.norm(obj.points @ best.R.T + best.t - (obj.points + [0.0, 0.0, 0.6]), axis=1).mean()
    assert error < 0.1 * mesh.diameter
