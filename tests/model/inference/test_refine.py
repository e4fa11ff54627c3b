import dataclasses

import numpy as np
import pytest
import torch

from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud, WarmStart
from model.inference.refine import RefineConfig, best_of_each, better_than, half_turns, icp, turned
from model.inference.render import facing_cosine
from model.inference.nearest import FieldPack, nearest_field
from model.se3 import random_rotation, rotation_angle, so3_exp


def ellipsoid(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface samples and outward normals of a 20 × 12 × 6 cm ellipsoid: no symmetry ICP could slide along."""
    axes = torch.tensor([0.10, 0.06, 0.03])
    u = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    return u * axes, torch.nn.functional.normalize(u / axes, dim=-1)


def fields_of(clouds: list[tuple[torch.Tensor, torch.Tensor]], which: torch.Tensor) -> tuple[FieldPack, torch.Tensor]:
    """What ``icp`` looks its matches up in: the clouds' nearest-point fields, and each pose's."""
    return FieldPack.of([nearest_field(points, normals) for points, normals in clouds]), which


# The lookup compiled (the CPU's default), the lookup as torch operations (a GPU's), the search.
MATCHES = pytest.mark.parametrize("match, compiled", [("lookup", True), ("lookup", False), ("search", False)],
                                  ids=["lookup", "lookup-torch", "search"])


@MATCHES
def test_icp_pulls_perturbed_poses_onto_the_observed_surface_despite_an_occluder(match, compiled):
    gen = torch.Generator().manual_seed(1)
    points, normals = ellipsoid(1500, gen)
    R_true, t_true = random_rotation(1, gen), torch.tensor([[0.02, -0.01, 0.8]])
    camera = torch.zeros(1, 3)
    posed, cos = facing_cosine(points, normals, R_true, t_true, camera)
    observed = posed[0][cos[0] < 0]
    observed = observed[torch.randperm(len(observed), generator=gen)[:300]]
    clutter = t_true + torch.tensor([0.0, 0.0, -0.15]) + 0.02 * torch.randn(40, 3, generator=gen)  # an occluder in front
    scene = torch.cat([observed, clutter])[torch.randperm(340, generator=gen)][None].expand(8, -1, -1)
    R = R_true @ so3_exp(0.12 * torch.randn(8, 3, generator=gen))
    t = t_true + 0.01 * torch.randn(8, 3, generator=gen)
    R_fit, t_fit = icp(scene, points, normals, R, t, camera.expand(8, 3), RefineConfig(match=match, compiled=compiled, scene_points=340),
                       fields_of([(points, normals)], torch.zeros(8, dtype=torch.long)))
    before = rotation_angle(R, R_true.expand(8, 3, 3))
    after = rotation_angle(R_fit, R_true.expand(8, 3, 3))
    assert float(before.min()) > 0.05
    assert float(after.max()) < 0.01
    assert float((t_fit - t_true).norm(dim=1).max()) < 2e-3


@pytest.mark.parametrize("bad", [dict(iterations=0), dict(trim=1.0), dict(scene_points=2), dict(batch_particles=0),
                                 dict(polish=-1), dict(flips=-1), dict(polish_iterations=0), dict(polish_model_points=2),
                                 dict(match="kdtree")])
def test_bad_refine_settings_are_refused(bad):
    with pytest.raises(ValueError, match="refine"):
        RefineConfig(**bad)


def mean_fit(hypotheses, obj, scene) -> float:
    """Mean distance from each observed point to the nearest model point at each hypothesis."""
    out = []
    for h in hypotheses:
        posed = obj.points @ h.R.T + h.t
        out.append(np.linalg.norm(scene[:, None] - posed[None], axis=-1).min(1).mean())
    return float(np.mean(out))


def test_refined_hypotheses_fit_the_depth_better_and_are_ranked_where_they_end(tiny_model, box_object, box_scene):
    params = InferenceParams(particles=6, steps=8, seed=3, selection="score")
    plain = PoseEstimator(tiny_model, refine=None).estimate(EstimationRequest(box_scene, box_object, params))
    refined = PoseEstimator(tiny_model).estimate(EstimationRequest(box_scene, box_object, params))  # ICP: the default
    # The same particles (one seed) before and after; the untrained model leaves some too far off
    # for 10 iterations to close, so the gain is in the mean.
    assert mean_fit(refined.hypotheses, box_object, box_scene) < 0.6 * mean_fit(plain.hypotheses, box_object, box_scene)
    # The ranking judges the refined poses: their scores are not the unrefined ones, and they are in order.
    by_particle = {h.particle: h.score_key for h in plain.hypotheses}
    assert all(h.score_key != by_particle[h.particle] for h in refined.hypotheses)
    scores = [h.score_key for h in refined.hypotheses]
    assert scores == sorted(scores)
    for h in refined.hypotheses:
        np.testing.assert_allclose(h.R @ h.R.T, np.eye(3), atol=1e-5)


@MATCHES
def test_icp_of_several_objects_in_one_padded_batch_equals_icp_of_each_alone(match, compiled):
    """The engine refines every particle of a device batch in one call, each against its own
    object cloud padded to the batch's largest: the same poses as one call per object."""
    from model.inference.objects import padded_clouds

    gen = torch.Generator().manual_seed(4)
    clouds = [ellipsoid(900, gen), ellipsoid(400, gen)]
    clouds[1] = (clouds[1][0] * 0.7, clouds[1][1])  # a smaller second object with fewer points
    camera = torch.zeros(6, 3)
    poses, scenes = [], []
    for points, normals in clouds:
        R_true, t_true = random_rotation(1, gen), torch.tensor([[0.01, 0.02, 0.7]])
        posed, cos = facing_cosine(points, normals, R_true, t_true, camera[:1])
        observed = posed[0][cos[0] < 0][:150]
        scenes.append(observed[None].expand(3, -1, -1))
        poses.append((R_true @ so3_exp(0.1 * torch.randn(3, 3, generator=gen)), t_true + 0.01 * torch.randn(3, 3, generator=gen)))
    config = RefineConfig(match=match, compiled=compiled, scene_points=150)
    alone = [icp(sc, p, n, R, t, camera[:3], config, fields_of([(p, n)], torch.zeros(3, dtype=torch.long)))
             for sc, (p, n), (R, t) in zip(scenes, clouds, poses)]
    points, normals, valid = padded_clouds(clouds)
    assert points.shape == (2, 900, 3) and valid.sum(1).tolist() == [900, 400]
    groups = torch.tensor([0, 0, 0, 1, 1, 1])
    fields = fields_of(clouds, groups)
    R_b, t_b = icp(torch.cat(scenes), points[groups], normals[groups], torch.cat([R for R, _ in poses]),
                   torch.cat([t for _, t in poses]), camera, config, fields)
    torch.testing.assert_close(R_b, torch.cat([R for R, _ in alone]), atol=1e-5, rtol=0)
    torch.testing.assert_close(t_b, torch.cat([t for _, t in alone]), atol=1e-6, rtol=0)
    # In searches of 4 particles (the second one spanning both objects): the same poses.
    R_c, t_c = icp(torch.cat(scenes), points[groups], normals[groups], torch.cat([R for R, _ in poses]),
                   torch.cat([t for _, t in poses]), camera, dataclasses.replace(config, batch_particles=4), fields)
    torch.testing.assert_close(R_c, R_b, atol=1e-5, rtol=0)
    torch.testing.assert_close(t_c, t_b, atol=1e-6, rtol=0)


def test_settled_poses_stop_iterating_and_end_where_every_iteration_would_take_them(monkeypatch):
    """A pose whose step is below the settling limits drops out of the iterations, so a batch whose
    poses start near the optimum costs a few searches, not ``iterations``; the poses end within
    what a metric can see of where running all iterations ends them."""
    import model.inference.refine as refine

    gen = torch.Generator().manual_seed(2)
    points, normals = ellipsoid(1500, gen)
    R_true, t_true = random_rotation(1, gen), torch.tensor([[0.02, -0.01, 1.6]])  # network units
    camera = torch.zeros(1, 3)
    posed, cos = facing_cosine(points, normals, R_true, t_true, camera)
    scene = posed[0][cos[0] < 0][:256][None].expand(6, -1, -1)
    R = R_true @ so3_exp(torch.cat([0.003 * torch.randn(5, 3, generator=gen), torch.tensor([[0.0, 0.5, 0.0]])]))
    t = t_true.expand(6, 3).clone()
    served = []
    real_step = refine.icp_step
    monkeypatch.setattr(refine, "icp_step", lambda scene, *a: served.append(len(scene)) or real_step(scene, *a))
    fields = fields_of([(points, normals)], torch.zeros(6, dtype=torch.long))
    config = RefineConfig(iterations=20, compiled=False)  # the torch loop, whose steps can be counted
    R_fit, t_fit = icp(scene, points, normals, R, t, camera.expand(6, 3), config, fields)
    R_all, t_all = icp(scene, points, normals, R, t, camera.expand(6, 3),
                       dataclasses.replace(config, settled_turn=0.0, settled_shift=0.0), fields)
    settling, every = served[: len(served) - 20], served[len(served) - 20:]
    assert every == [6] * 20
    assert len(settling) < 20 and sum(settling) < 0.5 * sum(every)
    assert settling[-1] < 6  # the near ones dropped out while the far one still turned
    assert float(rotation_angle(R_fit, R_all).max()) < 1e-3 and float((t_fit - t_all).norm(dim=-1).max()) < 1e-4


def test_the_compiled_lookup_takes_the_steps_of_the_torch_lookup():
    """The compiled loop (model.inference.icp_loop) is the torch lookup's arithmetic in float64:
    run in float64 too, the torch lookup ends every pose where it does, near starts that settle
    after a few iterations and far ones that run them all, of two objects in one padded batch."""
    from model.inference.objects import padded_clouds

    gen = torch.Generator().manual_seed(5)
    clouds = [ellipsoid(1200, gen), ellipsoid(500, gen)]
    clouds[1] = (clouds[1][0] * 0.6, clouds[1][1])
    camera = torch.tensor([[0.0, 0.0, 0.0]]).expand(8, 3)
    scenes, Rs, ts = [], [], []
    for points, normals in clouds:
        R_true, t_true = random_rotation(1, gen), torch.tensor([[-0.02, 0.03, 0.9]])
        posed, cos = facing_cosine(points, normals, R_true, t_true, camera[:1])
        observed = posed[0][cos[0] < 0]
        scenes.append(observed[torch.randperm(len(observed), generator=gen)[:200]][None].expand(4, -1, -1))
        spread = torch.tensor([0.002, 0.05, 0.2, 0.6])[:, None]  # settles at once .. half a turn off
        Rs.append(R_true @ so3_exp(spread * torch.randn(4, 3, generator=gen)))
        ts.append(t_true + spread / 10 * torch.randn(4, 3, generator=gen))
    groups = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    pack, _ = fields_of(clouds, groups)
    assert pack.index.dtype == torch.int16
    points, normals, _ = padded_clouds(clouds)
    args = torch.cat(scenes), points[groups], normals[groups], torch.cat(Rs), torch.cat(ts), camera
    config = RefineConfig(scene_points=200)
    R_c, t_c = icp(*args, config, (pack, groups))
    pack64 = dataclasses.replace(pack, lo=pack.lo.double(), hi=pack.hi.double())
    R_t, t_t = icp(*[x.double() for x in args], dataclasses.replace(config, compiled=False), (pack64, groups))
    assert R_c.dtype == torch.float32
    torch.testing.assert_close(R_c.double(), R_t, atol=1e-6, rtol=0)
    torch.testing.assert_close(t_c.double(), t_t, atol=1e-6, rtol=0)
    assert float(rotation_angle(R_c, torch.cat(Rs)).max()) > 0.1  # the far starts did move


def test_best_of_each_takes_the_smallest_keys_of_every_request_and_all_of_a_small_one():
    key = torch.tensor([0.5, 0.1, 0.9, 0.3, 7.0, 2.0, 1.0, 4.0])
    assert best_of_each(key, [4, 1, 3], 2).tolist() == [1, 3, 4, 6, 5]
    assert best_of_each(key, [8], 8).sort().values.tolist() == list(range(8))


def test_the_polish_iterates_again_on_the_best_fitting_particles_of_each_request(tiny_model, box_object, box_scene,
                                                                                 monkeypatch):
    """After one ICP iteration of every particle, the 2 particles of each request that fit the depth
    best iterate again on all the points: exactly those move, and the best fit of each request gets
    better than the first pass left it."""
    import model.inference.refine as engine

    calls = []
    real_icp = engine.icp
    monkeypatch.setattr(engine, "icp", lambda scene, points, normals, R, t, camera, config, fields:
                        calls.append((len(R), config)) or real_icp(scene, points, normals, R, t, camera, config, fields))
    coarse = RefineConfig(iterations=1, polish=0, flips=0)
    # Started near the box's pose, so that the particles' fits differ (far off, every point is past
    # the residual's cap and all fits tie).
    near = WarmStart(so3_exp(torch.tensor([[0.15, -0.1, 0.05]]))[0].numpy(), np.array([0.015, -0.02, 0.7]),
                     start_time=0.05, steps=2)
    requests = [EstimationRequest(box_scene, box_object, InferenceParams(particles=n, steps=8, seed=s, selection="score"),
                                  warm_start=near) for n, s in ((6, 3), (4, 5))]
    # A warm start only to begin near the pose: a light one (tracking's) would leave the polish out.
    plain = PoseEstimator(tiny_model, refine=coarse, verify=None, light_warm_starts=False).estimate_batch(requests)
    polished = PoseEstimator(tiny_model, refine=dataclasses.replace(coarse, polish=2, polish_iterations=20),
                             verify=None, light_warm_starts=False).estimate_batch(requests)
    assert [n for n, _ in calls] == [10, 10, 4]
    fine = calls[2][1]
    assert (fine.iterations, fine.scene_points, fine.model_points, fine.polish) == (20, 512, 1024, 0)
    for before, after in zip(plain, polished):
        fit_before = {h.particle: h.fit_residual for h in before.hypotheses}
        moved = {h.particle for h in after.hypotheses if not np.allclose(h.t, [x.t for x in before.hypotheses
                                                                               if x.particle == h.particle][0])}
        best_two = sorted(fit_before, key=fit_before.get)[:2]
        assert moved == set(best_two)
        assert min(h.fit_residual for h in after.hypotheses) < 0.97 * min(fit_before.values())


def test_half_turns_are_rotations_about_the_centroid_and_undo_themselves():
    gen = torch.Generator().manual_seed(2)
    points = torch.randn(500, 3, generator=gen) * torch.tensor([0.08, 0.04, 0.02]) + torch.tensor([0.01, 0.0, -0.02])
    F, c = half_turns(points)
    assert torch.allclose(c, points.mean(0))
    eye = torch.eye(3).expand(3, 3, 3)
    assert torch.allclose(F @ F.transpose(1, 2), eye, atol=1e-5) and torch.allclose(F @ F, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(F), torch.ones(3), atol=1e-5)
    # Each turn keeps its own axis (the cloud's longest first is not promised, only principal).
    R, t = random_rotation(3, gen), torch.randn(3, 3, generator=gen)
    R_f, t_f = turned(R, t, F, c.expand(3, 3))
    assert torch.allclose(R_f @ c + t_f, R @ c + t, atol=1e-5)  # the centroid stays where it was
    assert torch.allclose(rotation_angle(R_f, R), torch.full((3,), torch.pi), atol=1e-3)


def test_better_than_swaps_the_worst_fits_for_better_candidates_only():
    fit = torch.tensor([0.2, 0.9, 0.5, 0.7])
    out, won = better_than(fit, torch.tensor([0.6, 0.1, 0.95]))
    assert out.tolist() == [1, 3] and won.tolist() == [1, 0]  # 0.1 for 0.9, 0.6 for 0.7; not 0.95 for 0.5
    out, won = better_than(fit, torch.tensor([1.0]))
    assert out.tolist() == [] and won.tolist() == []


@pytest.mark.parametrize("before_icp", [False, True], ids=["turn-the-refined", "one-pass"])
def test_half_turns_bring_back_particles_started_the_wrong_way_round(tiny_model, before_icp):
    """Every particle starts half a turn from the true pose of an object with no symmetry, which ICP
    alone cannot undo: the half turns of the best-fitting particles put poses near the true one in
    place of worse fits, and the best fit becomes the right pose, whether the refined particles are
    turned and the turns refined again, or the particles are turned as they come and refined with
    their turns in one pass (``flips_before_icp``, a light warm start's). The camera sees only the
    box's top, which holds its in-plane turn loosely, so that where ICP ends from a turned pose
    depends on its exact matches: the search's, here; the lookup's matches differ by a cell."""
    import trimesh

    # A 10 × 6 × 4 cm box with a 4 cm cube on one corner: no half turn maps it onto itself.
    mesh = trimesh.util.concatenate([trimesh.creation.box((0.10, 0.06, 0.04)),
                                     trimesh.creation.box((0.04, 0.04, 0.04)).apply_translation([0.04, 0.03, 0.03])])
    points, faces = trimesh.sample.sample_surface(mesh, 1500, seed=0)
    obj = ObjectCloud(points.astype(np.float32), mesh.face_normals[faces].astype(np.float32))
    t_true = np.array([0.01, -0.02, 0.7], dtype=np.float32)
    facing = obj.normals[:, 2] < 0
    scene = obj.points[facing] + t_true
    F, c = half_turns(torch.as_tensor(obj.points))
    R_wrong, t_wrong = turned(torch.eye(3)[None], torch.as_tensor(t_true)[None], F[2:], c[None])
    start = WarmStart(R_wrong[0].numpy(), t_wrong[0].numpy(), start_time=0.02, steps=2)
    request = EstimationRequest(scene, obj, InferenceParams(particles=8, steps=4, seed=1, selection="score"),
                                warm_start=start)
    results = {}
    for flips in (0, 3):
        estimator = PoseEstimator(tiny_model, refine=RefineConfig(match="search", polish=0, flips=flips,
                                                                  flips_before_icp=before_icp), verify=None)
        best = min(estimator.estimate(request).hypotheses, key=lambda h: h.fit_residual)
        R_best = torch.as_tensor(best.R, dtype=torch.float32)[None]
        results[flips] = (best.fit_residual, float(rotation_angle(R_best, torch.eye(3)[None])[0]),
                          float(rotation_angle(R_best, R_wrong)[0]))
    (fit_off, off_truth, off_start), (fit_on, on_truth, on_start) = results[0], results[3]
    # The start is half a turn from the truth. Without the half turns the best fit stays the wrong
    # way round, nearer the start than the truth (ICP turns it only along the top face); with them
    # it is the right way round, nearer the truth than the start, whichever pass refines the turns.
    assert off_start < off_truth and on_truth < on_start
    assert fit_on < 0.9 * fit_off
