"""The Langevin step as one ONNX Runtime graph (model.inference.step_graph) against the eager step."""
import numpy as np
import pytest
import torch

from model.inference.estimator import PoseEstimator
from model.inference.latent_cache import LatentCacheConfig, PackedTables, packed_latents, posed_latents
from model.inference.sampler import SamplerConfig, initial_particles, langevin, langevin_update, step_noise
from model.inference.step_graph import SMALL_BATCH, StepGraph
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.se3 import random_rotation, rotation_angle
from server.inference import load_estimator
from server.settings import ConfigError
from model.evaluation.run import DEFAULT_CHECKPOINT
from model.data.objects import load_models

OBJECTS = DEFAULT_CHECKPOINT.parent.parent / "objects"

SMALL = LatentCacheConfig(directions=64, neighbours=3)


@pytest.fixture
def two_tables(tiny_model, box_object):
    """Two objects' tables on one grid: the box and a box of its first 300 points."""
    est = PoseEstimator(tiny_model, latent_cache=SMALL, runtime="torch")
    smaller = ObjectCloud(box_object.points[:300], box_object.normals[:300])
    return est.prepare(box_object), est.prepare(smaller)


def poses(n: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    return random_rotation(n, gen), 0.3 * torch.randn(n, 3, generator=gen) + torch.tensor([0.0, 0.0, 1.4])


def test_packed_tables_look_up_what_each_particles_own_table_gives(two_tables):
    a, b = two_tables
    packed = PackedTables.of([a, b, a], [3, 2, 1])
    assert len(packed.latents) == 2 * len(a.latents)  # the table met again is packed once
    assert packed.offset.tolist() == [0, 0, 0, 64, 64, 0]
    R, t = poses(6)
    camera = torch.zeros(6, 3)
    expected = posed_latents([a, b, a], R, t, camera, [3, 2, 1])
    got = packed_latents(packed.latents, packed.offset, packed.grid, packed.neighbours, R, t, camera)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_one_graph_step_moves_the_particles_as_the_eager_step_does(tiny_model, two_tables):
    a, b = two_tables
    counts = [3, 2]
    packed = PackedTables.of([a, b], counts)
    R, t = poses(5, seed=1)
    gen = torch.Generator().manual_seed(2)
    z_s = torch.randn(5, tiny_model.config.encoder.latent_vectors, 3, generator=gen)
    camera = torch.randn(5, 3, generator=gen) * 0.1
    time = torch.full((5,), 0.4)
    alpha, coef, noise = (torch.rand(5, 6, generator=gen) * 0.01 for _ in range(3))
    with torch.inference_mode():
        z_o = posed_latents([a, b], R, t, camera, counts)
        R_eager, t_eager = langevin_update(R, t, tiny_model.score(z_s, z_o, R, t, time), alpha, coef, noise)
        step = StepGraph(tiny_model, a.grid, a.neighbours).bind(z_s, camera, packed)
        R_graph, t_graph = step(R, t, time, alpha, coef, noise)
    assert not torch.allclose(R_eager, R)  # the step moved them
    torch.testing.assert_close(R_graph, R_eager, rtol=0, atol=2e-5)
    torch.testing.assert_close(t_graph, t_eager, rtol=0, atol=2e-5)


def test_a_short_run_through_the_graph_ends_where_the_eager_run_does(tiny_model, two_tables):
    a, _ = two_tables
    config = SamplerConfig(steps=4, noise_free_steps=2)
    diffusion = tiny_model.config.diffusion
    gen = torch.Generator().manual_seed(3)
    R0, t0 = initial_particles(6, config, diffusion, gen)
    noise = step_noise(6, config, gen)
    z_s = torch.randn(6, tiny_model.config.encoder.latent_vectors, 3, generator=gen)
    camera = torch.tensor([0.0, 0.0, -1.4]).expand(6, 3)
    groups = torch.zeros(6, dtype=torch.long)

    def latent_fn(R, t):
        return posed_latents([a], R, t, camera, [6])

    def score_fn(z_o, R, t, time):
        return tiny_model.score(z_s.repeat(len(R) // 6, 1, 1), z_o, R, t, time)

    with torch.inference_mode():
        eager = langevin(score_fn, latent_fn, R0, t0, noise, groups, config, diffusion)
        step = StepGraph(tiny_model, a.grid, a.neighbours).bind(z_s, camera, PackedTables.of([a], [6]))
        graph = langevin(score_fn, latent_fn, R0, t0, noise, groups, config, diffusion, step_fn=step)
    torch.testing.assert_close(graph.R, eager.R, rtol=0, atol=1e-4)
    torch.testing.assert_close(graph.t, eager.t, rtol=0, atol=1e-4)
    torch.testing.assert_close(graph.rank_key, eager.rank_key, rtol=1e-3, atol=1e-4)
    assert eager.encodes - graph.encodes == config.steps  # the graph's steps look their latents up inside it

    paper = SamplerConfig(steps=4, step_rule="particle_norm")
    with pytest.raises(ValueError, match="sigma2 rule"):
        langevin(score_fn, latent_fn, R0, t0, step_noise(6, paper, gen), groups, paper, diffusion, step_fn=step)


def test_the_shipped_model_answers_alike_through_the_graph_and_in_torch(tmp_path):
    """A trained model's search is stable: rounding apart, the graph's run returns the pose the
    eager run does (a random tiny model's is not: its particles swap places at a rounding)."""
    cache = LatentCacheConfig(cache_dir=tmp_path)
    mesh = load_models(OBJECTS, [1])[1]
    results = {}
    for runtime in ("torch", "onnxruntime"):
        est, _ = load_estimator(DEFAULT_CHECKPOINT, "cpu", bf16=False, latent_cache=cache, runtime=runtime)
        assert est.runtime == runtime
        obj = ObjectCloud.of(mesh, est.config.cloud.object_points)
        R = random_rotation(1, torch.Generator().manual_seed(6))[0].numpy()
        scene = obj.points @ R.T + np.array([0.02, -0.01, 0.65], np.float32)
        scene = scene[(obj.normals @ R.T)[:, 2] < 0]  # the camera-facing side
        results[runtime] = est.estimate(EstimationRequest(scene, obj, InferenceParams(particles=10, steps=10, seed=3)))
    a, b = results["torch"].best, results["onnxruntime"].best
    angle = float(rotation_angle(torch.as_tensor(a.R), torch.as_tensor(b.R)))
    assert np.degrees(angle) < 0.5 and np.linalg.norm(a.t - b.t) < 1e-3


def test_auto_takes_the_graph_on_a_cpu_with_the_latent_cache_only(tiny_model, box_object, monkeypatch):
    assert PoseEstimator(tiny_model).runtime == "torch"  # rendering: no tables to look up
    est = PoseEstimator(tiny_model, latent_cache=SMALL)
    assert est.runtime == "onnxruntime"
    stepped = []
    real_bind = StepGraph.bind
    monkeypatch.setattr(StepGraph, "bind", lambda self, z_s, *a: stepped.append(len(z_s)) or real_bind(self, z_s, *a))
    est.estimate_batch([EstimationRequest(box_object.points + np.array([0, 0, 0.7], np.float32), box_object,
                                          InferenceParams(particles=4, steps=2, seed=0))])
    assert stepped == [4]  # the request's 4 particles stepped through the graph


def test_a_weight_change_traces_the_graph_again(tiny_model, box_object):
    est = PoseEstimator(tiny_model, latent_cache=SMALL)
    table = est.prepare(box_object)
    first = est.step_graph(table.grid, table.neighbours)
    assert est.step_graph(table.grid, table.neighbours) is first
    with torch.no_grad():
        next(tiny_model.score_net.parameters()).add_(0.01)
    again = est.step_graph(table.grid, table.neighbours)
    assert again is not first and again.current(tiny_model) and not first.current(tiny_model)


@pytest.mark.parametrize("runtime, cache, match", [
    ("tensorrt", SMALL, "runtime must be one of auto, torch, onnxruntime"),
    ("onnxruntime", None, "latent cache off"),
])
def test_a_runtime_it_cannot_take_is_refused_by_name(tiny_model, runtime, cache, match):
    with pytest.raises(ValueError, match=match):
        PoseEstimator(tiny_model, latent_cache=cache, runtime=runtime)


def test_the_server_refuses_a_runtime_it_cannot_take(tmp_path):
    with pytest.raises(ConfigError, match="runtime: runtime must be one of"):
        load_estimator(DEFAULT_CHECKPOINT, "cpu", bf16=False, latent_cache=LatentCacheConfig(cache_dir=tmp_path),
                       runtime="tensorrt")


def test_warm_up_traces_the_graph_a_request_takes(tiny_model, box_object, box_scene, monkeypatch):
    est = PoseEstimator(tiny_model, latent_cache=SMALL)
    est.prepare(box_object)
    est.warm_up()
    monkeypatch.setattr(StepGraph, "__init__", lambda *a, **k: pytest.fail("a request traced the graph"))
    result = est.estimate(EstimationRequest(box_scene, box_object, InferenceParams(particles=4, steps=3, seed=0)))
    assert len(result.hypotheses) == 4


def test_a_small_batch_steps_on_one_thread_and_a_large_one_on_all_alike(tiny_model, two_tables):
    a, _ = two_tables
    graph = StepGraph(tiny_model, a.grid, a.neighbours, threads=2)
    assert sorted(graph.sessions) == [1, 2]
    results = []
    for n in (SMALL_BATCH, SMALL_BATCH + 1):
        R, t = poses(n, seed=9)
        gen = torch.Generator().manual_seed(10)
        z_s = torch.randn(n, tiny_model.config.encoder.latent_vectors, 3, generator=gen)
        six = torch.rand(n, 6, generator=gen) * 0.01
        with torch.inference_mode():
            moved = graph.bind(z_s, torch.zeros(n, 3), PackedTables.of([a], [n]))(R, t, torch.full((n,), 0.3), six, six, six)
            z_o = posed_latents([a], R, t, torch.zeros(n, 3), [n])
            eager = langevin_update(R, t, tiny_model.score(z_s, z_o, R, t, torch.full((n,), 0.3)), six, six, six)
        results.append((moved, eager))
    for (R_graph, t_graph), (R_eager, t_eager) in results:  # either session steps as torch does
        torch.testing.assert_close(R_graph, R_eager, rtol=0, atol=2e-5)
        torch.testing.assert_close(t_graph, t_eager, rtol=0, atol=2e-5)
