import numpy as np
import pytest

from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud, WarmStart


def test_results_are_ranked_deterministic_and_complete(estimator, box_object, box_scene):
    params = InferenceParams(particles=6, steps=8, seed=3, selection="score")
    a = estimator.estimate(EstimationRequest(box_scene, box_object, params))
    b = estimator.estimate(EstimationRequest(box_scene, box_object, params))
    assert [h.rank for h in a.hypotheses] == list(range(1, 7))
    keys = [h.rank_key for h in a.hypotheses]
    assert keys == sorted(keys)
    # No depth image: nothing weighs the denoising error, the default pipeline's score key.
    assert a.score_key_kind == a.rank_key_kind == "denoising_error"
    assert all(h.rank_key == h.score_key and h.score_norm > 0 for h in a.hypotheses)
    assert len({h.score_norm for h in a.hypotheses}) == 6  # the final score norm, a quantity of its own
    for ha, hb in zip(a.hypotheses, b.hypotheses):
        np.testing.assert_array_equal(ha.t, hb.t)
        np.testing.assert_array_equal(ha.R, hb.R)
    for h in a.hypotheses:
        np.testing.assert_allclose(h.R @ h.R.T, np.eye(3), atol=1e-5)
        assert np.isfinite(h.t).all() and h.latent_distance >= 0
    c = estimator.estimate(EstimationRequest(box_scene, box_object, InferenceParams(particles=6, steps=8, seed=4,
                                                                                    selection="score")))
    assert not np.allclose(a.best.t, c.best.t)


def test_the_default_rule_ranks_by_the_models_keys_and_the_fit_residual(estimator, box_object, box_scene):
    result = estimator.estimate(EstimationRequest(box_scene, box_object, InferenceParams(particles=6, steps=8, seed=3)))
    assert result.selection == "joint" and result.rank_key_kind == "joint"
    score = np.array([h.score_key for h in result.hypotheses])
    latent = np.array([h.latent_distance for h in result.hypotheses])
    fit = np.array([h.fit_residual for h in result.hypotheses])
    assert (fit > 0).all() and fit.min() < fit.max()  # the untrained model leaves most at the cap
    keys = score / score.min() + latent / latent.min() + (fit / fit.min()) ** 4
    np.testing.assert_allclose([h.rank_key for h in result.hypotheses], keys, rtol=1e-5)
    assert list(keys) == sorted(keys)


def test_batched_requests_equal_single_requests(tiny_model, box_object, box_scene):
    # Without ICP: from the untrained model's far-off poses its nearest-point matches can flip on
    # the batch's rounding (docs/service.md), which this test would read as a change of pose.
    estimator = PoseEstimator(tiny_model, refine=None)
    p1 = InferenceParams(particles=4, steps=6, seed=1)
    p2 = InferenceParams(particles=3, steps=6, seed=2, selection="latent", num_hypotheses=2)
    p3 = InferenceParams(particles=2, steps=4, render_interval=2, seed=3)
    requests = [EstimationRequest(box_scene, box_object, p) for p in (p1, p2, p3)]
    batched = estimator.estimate_batch(requests)
    for req, res in zip(requests, batched):
        alone = estimator.estimate(req)
        assert len(res.hypotheses) == len(alone.hypotheses)
        # A batch's GEMM blocking differs from a lone request's: float32 rounding, not a change of pose.
        for h1, h2 in zip(res.hypotheses, alone.hypotheses):
            np.testing.assert_allclose(h1.t, h2.t, atol=1e-4)
            np.testing.assert_allclose(h1.R, h2.R, atol=1e-4)
    assert len(batched[1].hypotheses) == 2 and batched[1].selection == "latent"
    dists = [h.latent_distance for h in batched[1].hypotheses]
    assert dists == sorted(dists)


def test_a_warm_start_draws_encodes_and_fits_its_own_scene_sample(tiny_model, box_object, box_scene):
    estimator = PoseEstimator(tiny_model)
    encoded = []
    encode = estimator.encode

    def spy(clouds, scene=False):
        if scene:
            encoded.append(tuple(clouds.shape))
        return encode(clouds, scene)
    estimator.encode = spy
    full = EstimationRequest(box_scene, box_object, InferenceParams(particles=4, steps=4, seed=0))
    first = estimator.estimate(full).best
    encoded.clear()

    def warm(sample):
        return EstimationRequest(box_scene, box_object, InferenceParams(particles=4, steps=4, seed=1),
                                 warm_start=WarmStart(first.R, first.t, 0.15, 1, scene_sample=sample))
    results = estimator.estimate_batch([full, warm(64), warm(None), warm(64)])
    points = tiny_model.config.cloud.points
    assert points != 64
    # One sampler run a sample size: the two warm starts of 64 points encode together.
    assert encoded == [(1, points, 3), (2, 64, 3), (1, points, 3)]
    for result in results[1:]:
        assert np.linalg.norm(result.best.t - first.t) < 0.05  # one small step from around the start
    with pytest.raises(ValueError, match="scene_sample must be ≥ 1"):
        WarmStart(first.R, first.t, 0.15, 1, scene_sample=0)


def test_hypotheses_are_in_metres_near_the_observed_cloud(estimator, box_object, box_scene):
    res = estimator.estimate(EstimationRequest(box_scene, box_object, InferenceParams(particles=8, steps=5)))
    centroid = box_scene.mean(0)
    # Particles start around the centroid with a std of 0.15 × 0.74 × 0.5 m ≈ 5.5 cm per axis, and
    # the untrained model's 5 steps and ICP move them a few cm more (measured on seeds 0-7: median
    # 3-6 cm, max 7-17 cm). A pose in network units (× 2) or millimetres would be far off.
    dist = [np.linalg.norm(h.t - centroid) for h in res.hypotheses]
    assert np.median(dist) < 0.08 and max(dist) < 0.25
    assert np.median([abs(h.t[2] - 0.7) for h in res.hypotheses]) < 0.08  # the box is 70 cm away


@pytest.mark.parametrize(
    "kwargs, field",
    [({"particles": 0}, "particles"), ({"steps": -1}, "steps"), ({"render_interval": 0}, "render_interval"),
     ({"selection": "oracle"}, "selection"), ({"num_hypotheses": -2}, "num_hypotheses")],
)
def test_bad_parameters_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        InferenceParams(**kwargs)


def test_bad_clouds_are_rejected(box_object):
    with pytest.raises(ValueError, match="scene points"):
        EstimationRequest(np.zeros((0, 3)), box_object)
    with pytest.raises(ValueError, match="NaN"):
        EstimationRequest(np.full((5, 3), np.nan), box_object)
    with pytest.raises(ValueError, match="object normals"):
        ObjectCloud(np.zeros((4, 3)), np.zeros((3, 3)))


def test_checkpoint_loads_into_an_estimator(tmp_path, tiny_model, box_object, box_scene):
    from model.network.checkpoint import save_checkpoint

    save_checkpoint(tiny_model, tmp_path / "m")
    est = PoseEstimator.from_checkpoint(tmp_path / "m.safetensors")
    params = InferenceParams(particles=3, steps=4)
    a = est.estimate(EstimationRequest(box_scene, box_object, params))
    b = PoseEstimator(tiny_model).estimate(EstimationRequest(box_scene, box_object, params))
    np.testing.assert_allclose(a.best.t, b.best.t, atol=1e-6)
