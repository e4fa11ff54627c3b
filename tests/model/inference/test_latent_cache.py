import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from particlepose.commands import main as cli
from model.data.objects import load_models, make_object, save_models
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.network.checkpoint import save_checkpoint, tables_beside
from model.inference.latent_cache import (
    BuildProgress, DirectionGrid, LatentCacheConfig, fibonacci_sphere, posed_latents,
)
from model.inference.render import partial_render
from model.se3 import random_rotation

SMALL = LatentCacheConfig(directions=64, neighbours=3)


class EncoderCalls:
    """Counts clouds passed through the encoder."""

    def __init__(self, model):
        self.clouds = 0
        model.encoder.register_forward_hook(self._hook)

    def _hook(self, module, args, output):
        self.clouds += args[0].shape[0]


def test_fibonacci_directions_are_unit_and_evenly_spread():
    d = fibonacci_sphere(500)
    assert torch.allclose(d.norm(dim=1), torch.ones(500), atol=1e-6)
    cos = d @ d.T - 2 * torch.eye(500)
    nearest = torch.arccos(cos.max(1).values.clamp(-1, 1))
    spacing = np.sqrt(4 * np.pi / 500)  # the side of an equal-area cell
    assert nearest.max() < 1.2 * spacing and nearest.min() > 0.5 * spacing
    assert torch.allclose(d.mean(0), torch.zeros(3), atol=5e-3)  # no hemisphere favoured


def test_lookup_at_a_table_direction_equals_render_and_encode(tiny_model, box_object):
    est = PoseEstimator(tiny_model, latent_cache=SMALL)
    table = est.prepare(box_object)
    samples = est.objects.samples(box_object)
    points, normals = samples.points, samples.normals
    unit = est.config.cloud.unit_m
    R = random_rotation(5, torch.Generator().manual_seed(3))
    camera = torch.tensor([0.2, -0.1, -1.4])
    # Poses that put the camera exactly at table directions 0, 7, 21, 40, 63 at the table distance.
    d = table.directions[[0, 7, 21, 40, 63]]
    t = camera - (R @ (d * (SMALL.distance_m / unit))[..., None])[..., 0]
    with torch.inference_mode():
        rendered = est.encode(partial_render(points, normals, R, t, est.config.cloud.points,
                                             camera=camera.expand(5, 3)))
        looked_up = table.latent(R, t, camera)
    assert torch.allclose(looked_up, rendered, atol=1e-3 * rendered.abs().max())


def test_lookup_blends_only_the_nearest_directions(tiny_model, box_object):
    table = PoseEstimator(tiny_model, latent_cache=SMALL).prepare(box_object)
    cos = table.directions @ table.directions[10]
    cos[10] = -1.0
    j = int(cos.argmax())  # the nearest neighbour of entry 10
    a, b = table.directions[10], table.directions[j]
    between = (a + b) / (a + b).norm()
    index, weight = table.blend(between[None])
    w = dict(zip(index[0].tolist(), weight[0].tolist()))
    # Halfway between two neighbouring entries: those two, equally weighed, and a lighter third.
    assert len(w) == SMALL.neighbours == 3 and {10, j} <= set(w)
    assert w[10] == pytest.approx(w[j], rel=1e-4) and sum(w.values()) == pytest.approx(1.0)
    third = min(w, key=w.get)
    assert third not in (10, j) and w[third] < w[10]
    expected = sum(wi * table.latents[i] for i, wi in w.items())
    torch.testing.assert_close(table.lookup(between[None])[0], expected)
    nearest = PoseEstimator(tiny_model, latent_cache=LatentCacheConfig(directions=64, neighbours=1))
    assert torch.equal(nearest.prepare(box_object).lookup(a[None])[0], table.latents[10])


def test_cached_estimates_encode_only_the_scene_and_are_deterministic(tiny_model, box_object, box_scene):
    est = PoseEstimator(tiny_model, latent_cache=SMALL)
    est.prepare(box_object)
    calls = EncoderCalls(tiny_model)
    params = InferenceParams(particles=6, steps=12, render_interval=1, seed=4)
    first = est.estimate(EstimationRequest(box_scene, box_object, params))
    assert calls.clouds == 1  # the scene; every step looks the object latent up
    assert first.object_encodes == 0
    again = est.estimate(EstimationRequest(box_scene, box_object, params))
    for h1, h2 in zip(first.hypotheses, again.hypotheses):
        np.testing.assert_array_equal(h1.R, h2.R)
        assert h1.score_norm == h2.score_norm
    # k does not matter with the cache: every step already sees the latent at its own pose.
    k10 = est.estimate(EstimationRequest(box_scene, box_object, InferenceParams(
        particles=6, steps=12, render_interval=10, seed=4)))
    np.testing.assert_array_equal(k10.best.t, first.best.t)


def test_disk_cache_is_reused_and_keyed_by_weights_and_object(tmp_path, tiny_model, box_object):
    config = LatentCacheConfig(directions=32, cache_dir=tmp_path)
    built = PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert len(list(tmp_path.glob("*.safetensors"))) == 1

    calls = EncoderCalls(tiny_model)
    loaded = PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert calls.clouds == 0
    assert torch.equal(loaded.latents, built.latents)

    with torch.no_grad():
        next(tiny_model.parameters()).add_(0.01)  # other weights: a new key, a new table
    PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert calls.clouds == 32
    assert len(list(tmp_path.glob("*.safetensors"))) == 2

    smaller = type(box_object)(box_object.points[:300], box_object.normals[:300])
    PoseEstimator(tiny_model, latent_cache=config).prepare(smaller)
    assert len(list(tmp_path.glob("*.safetensors"))) == 3


def test_a_corrupt_cache_file_is_rebuilt_and_reported(tmp_path, tiny_model, box_object, caplog):
    config = LatentCacheConfig(directions=32, cache_dir=tmp_path)
    good = PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    (path,) = tmp_path.glob("*.safetensors")
    path.write_bytes(b"not a safetensors file")
    with caplog.at_level(logging.WARNING, logger="model.inference.latent_cache"):
        rebuilt = PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert "unreadable" in caplog.text
    assert torch.equal(rebuilt.latents, good.latents)
    assert path.read_bytes() != b"not a safetensors file"


def test_prepare_without_a_cache_is_an_error(tiny_model, box_object):
    with pytest.raises(RuntimeError, match="no latent cache"):
        PoseEstimator(tiny_model).prepare(box_object)


@pytest.mark.parametrize("kwargs, field", [({"directions": 2}, "directions"), ({"distance_m": 0}, "distance_m"),
                                           ({"neighbours": 0}, "neighbours")])
def test_bad_cache_settings_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        LatentCacheConfig(**kwargs)


@pytest.mark.parametrize("n", [64, 642, LatentCacheConfig.directions, 10242])
def test_the_cube_map_finds_the_exact_nearest_directions(n):
    grid = DirectionGrid(fibonacci_sphere(n))
    d = torch.nn.functional.normalize(torch.randn(20000, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    index, cos = grid.nearest(d, 3)
    exact_cos, exact = (d @ grid.directions.T).topk(3, dim=1)
    assert torch.equal(index, exact) or torch.allclose(cos, exact_cos, atol=1e-6)  # ties may swap


def test_tables_of_one_size_share_a_grid_and_mixed_sizes_are_refused(tiny_model, box_object):
    a = PoseEstimator(tiny_model, latent_cache=SMALL).prepare(box_object)
    smaller = type(box_object)(box_object.points[:300], box_object.normals[:300])
    b = PoseEstimator(tiny_model, latent_cache=SMALL).prepare(smaller)
    assert a.grid is b.grid  # one nearest-direction search serves both in a batch
    other = PoseEstimator(tiny_model, latent_cache=LatentCacheConfig(directions=32)).prepare(box_object)
    R, t = torch.eye(3).expand(2, 3, 3), torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.2]])
    with pytest.raises(ValueError, match="differ in their directions"):
        posed_latents([a, other], R, t, torch.zeros(2, 3), [1, 1])


def test_tables_in_a_read_only_folder_are_used_and_never_written(tmp_path, tiny_model, box_object):
    shipped = tmp_path / "shipped"
    PoseEstimator(tiny_model, latent_cache=LatentCacheConfig(directions=32, cache_dir=shipped)).prepare(box_object)
    (file,) = shipped.glob("*.safetensors")
    stamp = file.stat().st_mtime_ns
    calls = EncoderCalls(tiny_model)
    config = LatentCacheConfig(directions=32, cache_dir=tmp_path / "cache", read_only_dirs=(shipped,))
    PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert calls.clouds == 0 and not (tmp_path / "cache").exists()

    with torch.no_grad():
        next(tiny_model.encoder.parameters()).add_(0.01)  # the shipped table no longer fits: build, in the cache
    PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert calls.clouds == 32 and len(list((tmp_path / "cache").glob("*.safetensors"))) == 1
    assert list(shipped.iterdir()) == [file] and file.stat().st_mtime_ns == stamp


def test_a_head_change_keeps_the_tables(tmp_path, tiny_model, box_object):
    config = LatentCacheConfig(directions=32, cache_dir=tmp_path)
    PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    calls = EncoderCalls(tiny_model)
    with torch.no_grad():
        next(tiny_model.score_net.parameters()).add_(0.01)  # latents depend on the encoder only
    PoseEstimator(tiny_model, latent_cache=config).prepare(box_object)
    assert calls.clouds == 0 and len(list(tmp_path.glob("*.safetensors"))) == 1


def test_from_checkpoint_reads_the_tables_shipped_beside_it(tmp_path, tiny_model):
    save_checkpoint(tiny_model, tmp_path / "m")
    assert tables_beside(tmp_path / "m") == tables_beside(tmp_path / "m.safetensors") == tmp_path / "m.latents"
    config = LatentCacheConfig(directions=32)
    assert PoseEstimator.from_checkpoint(tmp_path / "m", latent_cache=config).latent_cache.read_only_dirs == ()
    (tmp_path / "m.latents").mkdir()
    est = PoseEstimator.from_checkpoint(tmp_path / "m", latent_cache=config)
    assert est.latent_cache.read_only_dirs == (tmp_path / "m.latents",)
    assert PoseEstimator.from_checkpoint(tmp_path / "m").latent_cache is None


def test_the_shipped_tables_match_the_bundled_model_and_objects():
    """After a change of the encoder or a mesh, rerun tools/ship_tables.py (else every server
    start would encode all tables again)."""
    from model.data.objects import load_models
    from model.inference.types import ObjectCloud
    from model.evaluation.run import DEFAULT_CHECKPOINT

    est = PoseEstimator.from_checkpoint(DEFAULT_CHECKPOINT, latent_cache=LatentCacheConfig())
    calls = EncoderCalls(est.model)
    models = load_models(Path(__file__).resolve().parents[3] / "assets" / "objects")
    for obj_id, m in models.items():
        est.prepare(ObjectCloud.of(m, est.config.cloud.object_points))
        assert calls.clouds == 0, f"object {obj_id}: no shipped table for the bundled model"


def test_shipped_cache_stays_near_rendered_latents_at_random_off_grid_poses():
    """The shipped model's tables against render-and-encode at random rotations, 0.3-1.5 m and
    off-axis positions (model.evaluation.cache_fidelity). Measured on 2026-12-17 over 48 such poses of 3
    objects, seeds 0-2: mean gap 8.1-8.9 mm, 1.15-1.25 × the render's own sampling noise (two
    renders of one pose keeping other visible points), max 20-31 mm; over all 10 objects and 320
    poses, 8.3 mm mean against 6.6 mm of sampling noise. The bound: mean under 11 mm and under 1.5
    × the sampling noise, max under 45 mm."""
    from model.evaluation.cache_fidelity import latent_gaps, random_poses
    from model.data.objects import load_models
    from model.evaluation.run import DEFAULT_CHECKPOINT

    est = PoseEstimator.from_checkpoint(DEFAULT_CHECKPOINT, latent_cache=LatentCacheConfig())
    gen = torch.Generator().manual_seed(0)
    gaps = []
    with torch.inference_mode():
        for m in load_models(Path(__file__).resolve().parents[3] / "assets" / "objects", [2, 5, 8]).values():
            gaps.append(latent_gaps(est, ObjectCloud.of(m, est.config.cloud.object_points), *random_poses(16, gen), gen))
    cache = torch.cat([g["cache"] for g in gaps])
    noise = torch.cat([g["resample"] for g in gaps])
    assert float(cache.mean()) < 11.0 and float(cache.mean()) < 1.5 * float(noise.mean())
    assert float(cache.max()) < 45.0


def test_a_table_build_logs_its_progress_every_tenth_or_every_5_s(caplog):
    now = [0.0]
    progress = BuildProgress("obj 3", 1000, clock=lambda: now[0])
    with caplog.at_level(logging.INFO, logger="model.inference.latent_cache"):
        for done, t in ((50, 1.0), (100, 2.0), (150, 3.0), (160, 8.0), (500, 9.0), (1000, 20.0)):
            now[0] = t
            progress.update(done)
    assert caplog.messages == ["latent table obj 3: 100/1000 directions, 2 s elapsed, ETA 18 s",
                               "latent table obj 3: 160/1000 directions, 8 s elapsed, ETA 42 s",
                               "latent table obj 3: 500/1000 directions, 9 s elapsed, ETA 9 s",
                               "latent table obj 3: 1000 directions in 20 s"]
    assert caplog.records[0].fields == {"table": "obj 3", "directions_done": 100, "directions": 1000,
                                        "elapsed_s": 2.0, "eta_s": 18.0}


def test_build_tables_builds_each_table_once_where_the_server_looks(tmp_path, tiny_model, capsys, caplog):
    save_checkpoint(tiny_model, tmp_path / "bundle" / "model")
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    save_models(tmp_path / "bundle" / "objects", [make_object(1, "box", box.vertices, box.faces)])
    (tmp_path / "bundle" / "bundle.json").write_text('{"name": "tiny", "checkpoint": "model", "objects": "objects"}')
    args = ["build-tables", "--model", str(tmp_path / "bundle"), "--cache-dir", str(tmp_path / "cache"),
            "--directions", "300"]
    with caplog.at_level(logging.INFO, logger="model.inference.latent_cache"):
        assert cli(args) == 0
    first = capsys.readouterr().out.splitlines()
    assert first[0].startswith("obj 1 box: built in ") and first[-1].startswith("1 tables, 1 built; serve with ")
    (table,) = (tmp_path / "cache").glob("*.safetensors")
    assert first[0].endswith(f"{table}; 3 near-symmetric turns")  # a cuboid's half turns
    # The near-symmetries lie beside the tables, where the server reads them.
    (near,) = (tmp_path / "cache" / "symmetries").glob("*.json")
    assert len(json.loads(near.read_text())["turns"]) == 3
    assert re.fullmatch(r"latent table obj 1: 256/300 directions, \d+ s elapsed, ETA \d+ s", caplog.messages[0])
    assert caplog.messages[-1].startswith("latent table obj 1: 300 directions in ")

    assert cli(args) == 0
    assert capsys.readouterr().out.splitlines()[0] == f"obj 1 box: found {table}; 3 near-symmetric turns"
    # The server's estimator finds the same table: nothing to encode at its start.
    served = PoseEstimator.from_checkpoint(tmp_path / "bundle" / "model", latent_cache=LatentCacheConfig(
        directions=300, cache_dir=tmp_path / "cache"))
    calls = EncoderCalls(served.model)
    model = load_models(tmp_path / "bundle" / "objects")[1]
    served.prepare(ObjectCloud.of(model, served.config.cloud.object_points))
    assert calls.clouds == 0
