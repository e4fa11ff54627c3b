"""The accelerator code paths, run where there is no accelerator: the engine on the stand-in device
of ``fake_device`` must compute what it computes on the CPU and never mix a device tensor with a
CPU one (a CUDA error that a CPU-only test suite would otherwise never see)."""
import copy
import dataclasses

import numpy as np
import pytest
import torch
from fake_device import DEVICE, FakeDevice, OnDevice

from model.data.pointcloud import CameraIntrinsics
from model.data.objects import load_models
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.evaluation.run import DEFAULT_CHECKPOINT
from model.inference.latent_cache import LatentCacheConfig
from model.inference import residual
from model.inference.refine import RefineConfig
from model.inference.verify import DepthView
from server.inference import load_estimator

OBJECTS = DEFAULT_CHECKPOINT.parent.parent / "objects"
CAMERA = CameraIntrinsics(fx=143.1, fy=143.4, cx=81.3, cy=60.5, width=160, height=120)


def requests_of(scene, obj):
    """Two requests of one frame (one depth image, so checked together) and one without an image,
    with other particle counts and a render interval: one device batch of three problems."""
    depth = np.zeros((CAMERA.height, CAMERA.width), np.float32)
    depth[40:80, 60:100] = 0.7
    view = DepthView(depth, CAMERA)
    return [EstimationRequest(scene, obj, InferenceParams(particles=4, steps=4, seed=1), view=view),
            EstimationRequest(scene, obj, InferenceParams(particles=3, steps=4, seed=2, selection="latent"), view=view),
            EstimationRequest(scene, obj, InferenceParams(particles=2, steps=4, seed=3, render_interval=2))]


def assert_same_hypotheses(on_device, on_cpu):
    for a, b in zip(on_device, on_cpu, strict=True):
        assert [h.particle for h in a.hypotheses] == [h.particle for h in b.hypotheses]
        for ha, hb in zip(a.hypotheses, b.hypotheses):
            # The same kernels on the same data: equal up to the order of a reduction.
            np.testing.assert_allclose(ha.R, hb.R, atol=1e-6)
            np.testing.assert_allclose(ha.t, hb.t, atol=1e-6)
            assert ha.rank_key == pytest.approx(hb.rank_key, rel=1e-5)
            assert ha.free_space_violation == hb.free_space_violation


@pytest.mark.parametrize("cache", [False, True], ids=["rendered", "latent_cache"])
def test_the_engine_on_an_accelerator_device_computes_what_it_computes_on_the_cpu(
        tiny_model, box_object, box_scene, tmp_path, cache, monkeypatch):
    latent_cache = LatentCacheConfig(directions=64, cache_dir=tmp_path) if cache else None
    requests = requests_of(box_scene, box_object)
    # A device steps, runs ICP and reads the fit residual in torch: the CPU run it is held to does
    # too (the step graph and the compiled loops round otherwise).
    monkeypatch.setattr(residual, "COMPILED_ON_CPU", False)
    on_cpu = PoseEstimator(copy.deepcopy(tiny_model), latent_cache=latent_cache, runtime="torch",
                           refine=RefineConfig(compiled=False)).estimate_batch(requests)
    with FakeDevice():
        estimator = PoseEstimator(copy.deepcopy(tiny_model), device=DEVICE, latent_cache=latent_cache)
        assert all(isinstance(p, OnDevice) for p in estimator.model.parameters())
        on_device = estimator.estimate_batch(requests)
    assert_same_hypotheses(on_device, on_cpu)
    assert all(isinstance(h.R, np.ndarray) and h.free_space_violation is not None
               for r in on_device[:2] for h in r.hypotheses)


def test_the_shipped_model_loads_and_serves_on_an_accelerator_device(tmp_path, monkeypatch):
    """The server's loader: checkpoint, shipped latent tables, default pipeline (ICP, check)."""
    cache = LatentCacheConfig(cache_dir=tmp_path)
    cpu, _ = load_estimator(DEFAULT_CHECKPOINT, "cpu", bf16=False, latent_cache=cache, runtime="torch")
    cpu.refine = dataclasses.replace(cpu.refine, compiled=False)  # ICP and the residual in torch, as on the device
    monkeypatch.setattr(residual, "COMPILED_ON_CPU", False)
    mesh = load_models(OBJECTS, [1])[1]
    obj = ObjectCloud.of(mesh, cpu.config.cloud.object_points)  # as the server samples it: the shipped table's
    scene = obj.points[obj.normals[:, 2] < 0] + np.array([0.0, 0.0, 0.6], dtype=np.float32)
    requests = [EstimationRequest(scene, obj, InferenceParams(particles=6, steps=6, seed=5))]
    on_cpu = cpu.estimate_batch(requests)
    with FakeDevice():
        estimator, info = load_estimator(DEFAULT_CHECKPOINT, DEVICE, bf16=False, latent_cache=cache)
        on_device = estimator.estimate_batch(requests)
    assert info.device == "meta"
    assert_same_hypotheses(on_device, on_cpu)


def test_the_stand_in_device_refuses_what_cuda_refuses():
    with FakeDevice():
        x = torch.ones(2, 3).to(DEVICE)
        with pytest.raises(RuntimeError, match="one device"):
            x @ torch.ones(3, 1)  # a CPU tensor left behind
        with pytest.raises(TypeError):
            x.numpy()
        assert float((x * torch.tensor(2.0)).sum()) == 12.0  # a 0-dim CPU tensor is a scalar
        assert x.cpu().numpy().sum() == 6.0
