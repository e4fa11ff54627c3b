import dataclasses

import numpy as np
import pytest
import torch

from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams
from model.inference.residual import diameter, distance_field
from model.inference.second_look import SecondLookConfig, explained, first_stands, second_cloud
from model.se3 import so3_exp


def sphere(n: int, radius: float, seed: int = 0) -> torch.Tensor:
    p = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))
    return p / p.norm(dim=1, keepdim=True) * radius


def elongated():
    """A 10 × 4 × 2 cm ellipsoid's surface, so that a turned pose leaves its tips unexplained."""
    return sphere(3000, 0.05) * torch.tensor([1.0, 0.4, 0.2])


def runs_at(estimator: PoseEstimator, poses: list[tuple[np.ndarray, np.ndarray]], monkeypatch,
            seconds: list | None = None) -> list:
    """Every run's requests, as the estimator runs them, with run k's poses all put at
    ``poses[k]`` (runs after the last pose as they come): the untrained model's poses are anywhere.
    ``seconds``: each run's results' times are appended to it as they come."""
    runs = []
    run = estimator.estimate_once

    def run_at_the_pose(batch):
        results = run(batch)
        runs.append(list(batch))
        if seconds is not None:
            seconds.append([r.seconds for r in results])
        if len(runs) <= len(poses):
            R, t = poses[len(runs) - 1]
            for res in results:
                res.hypotheses = [dataclasses.replace(h, R=R, t=t) for h in res.hypotheses]
        return results

    monkeypatch.setattr(estimator, "estimate_once", run_at_the_pose)
    return runs


def first_estimate_at(estimator: PoseEstimator, pose: tuple[np.ndarray, np.ndarray], monkeypatch) -> list:
    """:func:`runs_at` with the first run's poses put at ``pose``."""
    return runs_at(estimator, [pose], monkeypatch)


def test_a_point_is_explained_by_any_of_the_poses_near_it():
    model = elongated()
    field = distance_field(model)
    R = torch.stack([torch.eye(3), so3_exp(torch.tensor([0.0, 0.0, 1.5]))])
    t = torch.tensor([[0.0, 0.0, 0.6], [0.0, 0.0, 0.6]])
    on_a, on_b = model[:200] @ R[0].T + t[0], model[200:400] @ R[1].T + t[1]
    # The tips of the second pose lie far from the first pose's surface.
    tips_b = on_b[(model[200:400, 0].abs() > 0.04)]
    far = torch.full((50, 3), 0.6) + torch.tensor([0.3, 0.0, 0.0])
    scene = torch.cat([on_a, tips_b, far])
    both = explained(field, scene, R, t, within=0.1)
    first = explained(field, scene, R[:1], t[:1], within=0.1)
    assert both[: len(on_a) + len(tips_b)].all() and not both[-50:].any()
    assert first[: len(on_a)].all() and not first[len(on_a):].any()


def test_within_sets_how_far_off_the_surface_a_point_may_lie():
    model = sphere(3000, 0.05)
    field = distance_field(model)
    shell = sphere(400, 0.05 + 0.05 * diameter(model), seed=3)  # 0.05 diameters outside the surface
    pose = torch.eye(3)[None], torch.zeros(1, 3)
    assert explained(field, shell, *pose, within=0.1).all()
    assert not explained(field, shell, *pose, within=0.02).any()


@pytest.mark.parametrize("far_share, reruns", [(0.01, False), (0.2, True), (0.6, False)])
def test_the_first_estimate_stands_unless_a_minority_worth_a_second_run_is_unexplained(far_share, reruns):
    model = sphere(3000, 0.05)
    field = distance_field(model)
    n_far = int(1000 * far_share)
    scene = torch.cat([model[: 1000 - n_far], torch.full((n_far, 3), 1.0)])
    keep = second_cloud(SecondLookConfig(), field, scene, torch.eye(3)[None], torch.zeros(1, 3))
    if not reruns:
        assert keep is None
    else:
        assert keep is not None and keep[: 1000 - n_far].all() and not keep[1000 - n_far:].any()


@pytest.mark.parametrize("setting", [{"top": 0}, {"within": 0.0}, {"within": 0.2}, {"min_dropped": 1.5},
                                     {"min_kept": -0.1}, {"min_points": 0}, {"shared_start_time": 0.0},
                                     {"first_fit_margin": -0.1}, {"first_fit_margin": 1.0}])
def test_bad_settings_are_refused_by_name(setting):
    with pytest.raises(ValueError, match=f"second look {next(iter(setting))}"):
        SecondLookConfig(**setting)


def test_the_estimator_looks_again_at_the_points_its_best_poses_explain(tiny_model, box_object, box_scene, monkeypatch):
    truth = np.eye(3), np.array([0.01, -0.02, 0.7])  # box_scene's pose
    background = box_scene[:150] + np.array([0.0, 0.0, 0.3], dtype=np.float32)  # a surface 30 cm behind
    params = InferenceParams(particles=4, steps=3, seed=1)
    requests = [EstimationRequest(np.concatenate([box_scene, background]), box_object, params),
                EstimationRequest(box_scene, box_object, params)]
    estimator = PoseEstimator(tiny_model, second_look=SecondLookConfig())
    runs = first_estimate_at(estimator, truth, monkeypatch)
    first, second = estimator.estimate_batch(requests)
    assert len(runs) == 2 and len(runs[1]) == 1  # only the cloud with background ran again
    np.testing.assert_array_equal(runs[1][0].scene_points, box_scene)  # every box point kept, the background gone
    assert runs[1][0].warm_start is None  # a full search again
    assert first.second_look_dropped == pytest.approx(len(background) / (len(box_scene) + len(background)))
    assert second.second_look_dropped == 0.0
    assert first.seconds > 0 and set(first.stage_seconds) >= {"steps", "encode"}
    # The second look's residuals leave the background out; the whole-cloud fit, which a track
    # compares with the next frame's, counts it (each of its points at the cap).
    assert first.whole_cloud_fit == pytest.approx(estimator.whole_cloud_fit(requests[0], first.best), abs=1e-9)
    assert first.whole_cloud_fit > estimator.whole_cloud_fit(requests[1], first.best) + 1e-4


def test_without_a_second_look_the_whole_cloud_fit_is_the_best_poses_own(tiny_model, box_object, box_scene):
    estimator = PoseEstimator(tiny_model, second_look=SecondLookConfig())
    request = EstimationRequest(box_scene, box_object, InferenceParams(particles=4, steps=3, seed=5))
    result = estimator.estimate(request)
    assert result.second_look_dropped == 0.0
    assert result.whole_cloud_fit == result.best.fit_residual
    # Measured again the way the estimate sampled the cloud, it is the same number.
    assert estimator.whole_cloud_fit(request, result.best) == pytest.approx(result.best.fit_residual, rel=1e-5)


def test_without_a_second_look_the_estimator_runs_once(tiny_model, box_object, box_scene, monkeypatch):
    estimator = PoseEstimator(tiny_model)
    calls = []
    run = estimator.estimate_once
    monkeypatch.setattr(estimator, "estimate_once", lambda batch: calls.append(1) or run(batch))
    far = np.concatenate([box_scene, box_scene[:150] + np.float32(0.3)])
    result = estimator.estimate(EstimationRequest(far, box_object, InferenceParams(particles=4, steps=3)))
    assert calls == [1] and result.second_look_dropped == 0.0


@pytest.mark.parametrize("light", [True, False])
def test_a_light_warm_start_leaves_out_the_second_look_and_the_polish(tiny_model, box_object, box_scene, monkeypatch,
                                                                      light):
    import model.inference.refine as engine
    from model.inference.types import WarmStart

    truth = np.eye(3), np.array([0.01, -0.02, 0.7])
    background = box_scene[:150] + np.array([0.0, 0.0, 0.3], dtype=np.float32)
    estimator = PoseEstimator(tiny_model, second_look=SecondLookConfig(), light_warm_starts=light)
    polishes, runs = [], []
    icp = engine.icp
    monkeypatch.setattr(engine, "icp", lambda *a: polishes.append(a[6].iterations == a[6].polish_iterations
                                                                   and a[6].scene_points == a[6].polish_scene_points)
                        or icp(*a))
    run = estimator.estimate_once

    def at_the_truth(batch):
        runs.append(len(batch))
        results = run(batch)
        for res in results:  # as if the first estimate were right: the background is left unexplained
            res.hypotheses = [dataclasses.replace(h, R=truth[0], t=truth[1]) for h in res.hypotheses]
        return results

    monkeypatch.setattr(estimator, "estimate_once", at_the_truth)
    request = EstimationRequest(np.concatenate([box_scene, background]), box_object,
                                InferenceParams(particles=4, steps=3, seed=1),
                                warm_start=WarmStart(truth[0], truth[1], 0.15, 1))
    result = estimator.estimate(request)
    assert (runs, result.second_look_dropped == 0.0) == (([1], True) if light else ([1, 1], False))
    assert any(polishes) is not light  # the polish's own settings reached ICP only for the full warm start


def test_shared_clouds_give_each_box_the_points_its_object_explains_nearer():
    from model.inference.second_look import shared_clouds

    ball, rod = sphere(3000, 0.05), elongated()
    fields = [distance_field(ball), distance_field(rod)]
    pose_a = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.6]])
    pose_b = torch.eye(3)[None], torch.tensor([[0.09, 0.0, 0.62]])  # touching the ball's side
    on_a, on_b = ball[:400] + pose_a[1], rod[:400] + pose_b[1]
    far = torch.full((60, 3), 1.0)
    # Each box holds all of both objects' points and some of the scene behind.
    candidates = [torch.cat([on_a, on_b, far]), torch.cat([on_b, on_a, far])]
    firsts = [np.zeros(len(c), dtype=bool) for c in candidates]
    keep_a, keep_b = shared_clouds(SecondLookConfig(), fields, candidates, [pose_a, pose_b], firsts)
    assert keep_a[:400].mean() > 0.95 and keep_a[400:800].mean() < 0.1 and not keep_a[800:].any()
    assert keep_b[:400].mean() > 0.95 and keep_b[400:800].mean() < 0.1 and not keep_b[800:].any()
    # Alone, the ball's box keeps whatever lies on the ball, the rod's points near it too.
    alone, = shared_clouds(SecondLookConfig(), fields[:1], candidates[:1], [pose_a], firsts[:1])
    assert alone[:400].all() and keep_a.sum() < alone.sum()
    # Where the first cloud was already what the second look would keep, the first estimate stands.
    assert shared_clouds(SecondLookConfig(), fields, candidates, [pose_a, pose_b], [keep_a, keep_b]) == [None, None]


def test_shared_clouds_leave_the_first_estimate_where_too_few_points_are_explained():
    from model.inference.second_look import shared_clouds

    ball = sphere(3000, 0.05)
    pose = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.6]])
    candidates = [torch.cat([ball[:10] + pose[1], torch.full((500, 3), 1.0)])]
    first = [np.ones(510, dtype=bool)]
    assert shared_clouds(SecondLookConfig(min_points=32), [distance_field(ball)], candidates, [pose], first) == [None]


def half_seen_box_query(box_scene: np.ndarray, box_object) -> tuple[EstimationRequest, np.ndarray]:
    """A box query whose box segmentation gave the object only half its points: its region holds
    them all, and background 0.3 m behind. ``-> (request, background)``."""
    from model.inference.types import BoxRegion

    background = box_scene[:150] + np.array([0.0, 0.0, 0.3], dtype=np.float32)
    first = np.zeros(len(box_scene) + len(background), dtype=bool)
    first[: len(box_scene) // 2] = True
    region = BoxRegion(np.concatenate([box_scene, background]), first, frame=7)
    return EstimationRequest(box_scene[: len(box_scene) // 2], box_object, InferenceParams(particles=4, steps=3, seed=1),
                             region=region), background


def test_the_estimator_shares_a_frame_s_box_candidates_out_by_its_first_estimates(tiny_model, box_object, box_scene,
                                                                                  monkeypatch):
    truth = np.eye(3), np.array([0.01, -0.02, 0.7])  # box_scene's pose
    request, background = half_seen_box_query(box_scene, box_object)
    # The untrained model's second look fits worse than the first's true pose: here it always replaces it.
    estimator = PoseEstimator(tiny_model, second_look=SecondLookConfig(first_fit_margin=None))
    runs = first_estimate_at(estimator, truth, monkeypatch)
    result, = estimator.estimate_batch([request])
    assert len(runs) == 2
    # The points the box segmentation had left out are back, and the estimate starts again from the first's pose.
    np.testing.assert_array_equal(runs[1][0].scene_points, box_scene)
    start = runs[1][0].warm_start
    np.testing.assert_array_equal(start.t, truth[1])
    assert start.start_time == SecondLookConfig().shared_start_time and start.steps == 1  # ceil(0.15 × 3)
    assert result.second_look_dropped == pytest.approx(len(background) / (len(box_scene) + len(background)))


@pytest.mark.parametrize("first_off_m, second_off_m", [(0.0, 0.04), (0.008, 0.0)])
def test_a_box_s_first_estimate_stands_where_it_fits_the_second_look_s_cloud_better(
        tiny_model, box_object, box_scene, monkeypatch, first_off_m, second_off_m):
    truth = np.eye(3), np.array([0.01, -0.02, 0.7])  # box_scene's pose
    first_pose = truth[0], truth[1] + np.array([0.0, first_off_m, 0.0])
    second_pose = truth[0], truth[1] + np.array([0.0, second_off_m, 0.0])
    first_stays = first_off_m < second_off_m
    request, background = half_seen_box_query(box_scene, box_object)
    estimator = PoseEstimator(tiny_model, second_look=SecondLookConfig(first_fit_margin=0.05))
    seconds = []
    runs = runs_at(estimator, [first_pose, second_pose], monkeypatch, seconds)
    weighed = []
    measure = estimator.cloud_fits
    monkeypatch.setattr(estimator, "cloud_fits", lambda req, hs: weighed.append((req, hs)) or measure(req, hs))
    result, = estimator.estimate_batch([request])
    assert len(runs) == 2
    # Both poses were weighed on the second look's own cloud.
    assert weighed[0][0] is runs[1][0] and len(weighed[0][1]) == 2
    kept = first_pose if first_stays else second_pose
    np.testing.assert_allclose(result.best.t, kept[1])
    if first_stays:  # the first estimate's answer
        assert result.second_look_dropped == 0.0
    else:  # the second look's answer: the background, and what the first pose left unexplained, out
        assert result.second_look_dropped >= len(background) / (len(box_scene) + len(background))
    # Either way the answer costs both looks.
    assert result.seconds == pytest.approx(seconds[0][0] + seconds[1][0])
    assert set(result.stage_seconds) >= {"steps", "encode"}


def test_first_stands_only_where_it_fits_better_by_the_margin():
    assert first_stands(SecondLookConfig(first_fit_margin=0.0), 0.0039, 0.0040)
    assert not first_stands(SecondLookConfig(first_fit_margin=0.05), 0.0039, 0.0040)
    assert first_stands(SecondLookConfig(first_fit_margin=0.05), 0.0037, 0.0040)
    assert not first_stands(SecondLookConfig(first_fit_margin=None), 0.0, 0.0040)


def test_a_box_s_second_look_is_refined_in_full_where_tracks_are_light(tiny_model, box_object, box_scene, monkeypatch):
    """The second look of a frame's boxes starts from the first look's poses, but it is no track:
    ``light_warm_starts`` (the server's ``tracking_light``) leaves its polish in."""
    import model.inference.refine as engine

    truth = np.eye(3), np.array([0.01, -0.02, 0.7])
    request, _ = half_seen_box_query(box_scene, box_object)
    estimator = PoseEstimator(tiny_model, second_look=SecondLookConfig(), light_warm_starts=True)
    runs = first_estimate_at(estimator, truth, monkeypatch)
    polished_in_run = []
    icp = engine.icp
    monkeypatch.setattr(engine, "icp", lambda *a: polished_in_run.append(
        len(runs) if a[6].scene_points == a[6].polish_scene_points else None) or icp(*a))
    estimator.estimate_batch([request])
    assert len(runs) == 2 and runs[1][0].warm_start is not None and not runs[1][0].warm_start.tracking
    assert set(polished_in_run) - {None} == {0, 1}  # a polish in the first look and in the second
