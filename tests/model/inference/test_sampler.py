import math

import pytest
import torch

from model.network.config import DiffusionConfig, tiny
from model.network.encoder import equivariant_latent
from model.inference.types import EstimationRequest, InferenceParams
from model.inference.render import partial_render
from model.inference.sampler import SamplerConfig, initial_particles, langevin, step_noise
from model.se3 import random_rotation, rotation_angle, so3_exp, so3_log, transform_points
from model.network.score_net import to_hypothesis_frame


def test_latent_transform_equals_reencoding_while_visible_set_is_unchanged(tiny_model, box_object):
    """The between-render update z_o ← R L + t is exact for an unchanged visible set."""
    cfg = tiny()
    pts = torch.tensor(box_object.points) / cfg.cloud.unit_m
    nrm = torch.tensor(box_object.normals)
    with torch.no_grad():
        for p in tiny_model.encoder.parameters():
            p.copy_(torch.randn_like(p) / p.shape[-1] ** 0.5)
    R1 = torch.eye(3)[None]
    t1 = torch.tensor([[0.0, 0.0, 1.4]])
    # Roll about the viewing axis plus a small shift: the same faces stay camera-facing.
    R2 = so3_exp(torch.tensor([[0.0, 0.0, 0.4]]))
    t2 = torch.tensor([[0.02, -0.01, 1.41]])
    render1 = partial_render(pts, nrm, R1, t1, cfg.cloud.points)
    render2 = partial_render(pts, nrm, R2, t2, cfg.cloud.points)
    # Same visible points, in the same order, only moved.
    torch.testing.assert_close(render2, transform_points(R2 @ R1.transpose(1, 2), t2, render1 - t1), atol=1e-5, rtol=0)
    with torch.no_grad():
        z1 = equivariant_latent(tiny_model.encoder, render1)
        z2 = equivariant_latent(tiny_model.encoder, render2)
    moved = transform_points(R2, t2, to_hypothesis_frame(z1, R1, t1))
    assert (moved - z2).norm() / z2.norm() < 1e-5


@pytest.mark.parametrize("k, expected", [(1, 101 + 1 + 6), (10, 11 + 1), (7, 15 + 1)])
def test_render_interval_sets_the_number_of_encoder_calls(estimator, box_object, box_scene, k, expected):
    calls = []
    estimator.model.encoder.register_forward_hook(lambda module, args, out: calls.append(len(args[0])))
    params = InferenceParams(particles=3, steps=100, render_interval=k)
    result = estimator.estimate(EstimationRequest(box_scene, box_object, params))
    # One scene encode plus ⌊100/k⌋ + 1 object renders of all 3 particles, and the refined poses
    # once more (ICP moved them off the last render); at k = 1 the denoising ranking renders its
    # 3 × 2 draws too, at k > 1 it moves the refined poses' render.
    assert calls == [1] + [3] * expected
    assert result.object_encodes == expected


def analytic_score(R_star, t_star, diffusion):
    """Exact score of a Gaussian of the schedule's width around (R*, t*), in the sampler's
    convention: translation in the camera frame, rotation body-frame."""
    from model.network.diffusion import noise_scales

    def score_fn(z_o, R, t, time):
        std = noise_scales(time, diffusion)
        delta = torch.cat([t_star - t, so3_log(R.transpose(1, 2) @ R_star)], dim=1)
        return delta / std**2

    return score_fn


@pytest.mark.parametrize("step_scale, noise_scale", [(0.3, 0.01), (1.0, 0.01), (1.0, 0.3)])
def test_sampler_brings_particles_to_the_mode_of_an_analytic_score(step_scale, noise_scale):
    diffusion = DiffusionConfig(rotation_scale=2.0, translation_scale=0.15)
    config = SamplerConfig(steps=100, step_scale=step_scale, noise_scale=noise_scale)
    gen = torch.Generator().manual_seed(0)
    R_star = random_rotation(1, gen)
    t_star = torch.tensor([[0.05, -0.02, 0.03]])
    R, t = initial_particles(50, config, diffusion, gen)
    noise = step_noise(50, config, gen)
    out = langevin(
        analytic_score(R_star, t_star, diffusion),
        lambda R, t: t[:, None, :],  # any equivariant "latent": the sampler only moves it
        R, t, noise, torch.zeros(50, dtype=torch.long), config, diffusion,
    )
    # Antipodal starts (≈ π away) sit on the cut locus of the analytic score; all others converge.
    start_angle = rotation_angle(R, R_star.expand_as(R))
    converging = start_angle < math.pi - 0.2
    assert int(converging.sum()) >= 40
    err_rot = rotation_angle(out.R, R_star.expand_as(out.R))[converging]
    err_t = (out.t - t_star).norm(dim=1)[converging]
    assert float(err_rot.max()) < 1e-2
    assert float(err_t.max()) < 1e-3


def test_score_norm_step_rule_runs_per_group():
    """The paper's step α = γ / mean‖s‖² is shared only within a group: a group whose scores are
    large must not shrink the other group's steps."""
    diffusion = DiffusionConfig()
    config = SamplerConfig(steps=3, step_rule="score_norm", step_scale=0.48, noise_free_steps=3, rank_units="score")
    R = torch.eye(3).expand(4, 3, 3)
    t = torch.zeros(4, 3)
    seen = []

    def score_fn(z_o, R, t, time):
        s = torch.tensor([[1.0, 0, 0, 0, 0, 0]] * 2 + [[100.0, 0, 0, 0, 0, 0]] * 2)
        seen.append(s)
        return s

    out = langevin(score_fn, lambda R, t: t[:, None], R, t, torch.zeros(3, 4, 6),
                   torch.tensor([0, 0, 1, 1]), config, diffusion)
    # Group 0: α = 0.48 / 1² → step 0.48 per iteration; group 1: α = 0.48 / 100² → 0.0048.
    torch.testing.assert_close(out.t[:, 0], torch.tensor([1.44, 1.44, 0.0144, 0.0144]))


def test_denoising_error_is_the_dsm_loss_of_the_pose_under_an_analytic_score():
    """Under the exact score of a point mass at (R*, t*), a particle there has zero denoising
    error, and one displaced by d in translation has error mean_τ ‖d / std_t(τ)‖²."""
    from model.network.diffusion import noise_scales
    from model.inference.sampler import denoising_error

    diffusion = DiffusionConfig(rotation_scale=2.0, translation_scale=0.25)
    config = SamplerConfig(rank_units="denoising", rank_times=(0.05, 0.2), rank_draws=3)
    gen = torch.Generator().manual_seed(0)
    R_star = random_rotation(1, gen)
    t_star = torch.tensor([[0.05, -0.02, 0.03]])
    shift = torch.tensor([0.0, 0.03, 0.0])
    R = torch.cat([R_star, R_star, R_star @ so3_exp(torch.tensor([[0.0, 0.6, 0.0]]))])
    t = torch.cat([t_star, t_star + shift, t_star])
    noise = step_noise(3, config, gen)[config.steps:]
    err = denoising_error(analytic_score(R_star, t_star, diffusion), lambda R, t: t[:, None, :], R, t, noise,
                          config, diffusion)
    std_t = noise_scales(torch.tensor(config.rank_times), diffusion)[:, 0]
    expected = (shift.norm() ** 2 / std_t**2).mean()
    assert float(err[0]) < 1e-8
    torch.testing.assert_close(err[1], expected, rtol=1e-4, atol=0)
    assert float(err[2]) > 1.0  # 0.6 rad off, against rotation stds of 0.44 and 0.84 rad
    assert torch.argsort(err).tolist()[0] == 0


def test_the_ranking_judges_the_refined_poses():
    """A refinement hook moves the final particles before they are ranked: the sampler returns
    the moved poses, ranked by their own denoising error, not by that of where the steps ended."""
    from model.inference.sampler import denoising_error

    diffusion = DiffusionConfig(rotation_scale=2.0, translation_scale=0.25)
    config = SamplerConfig(steps=5, rank_times=(0.05, 0.2), rank_draws=3)
    gen = torch.Generator().manual_seed(2)
    R_star = random_rotation(1, gen)
    t_star = torch.tensor([[0.05, -0.02, 0.03]])
    score = analytic_score(R_star, t_star, diffusion)
    shifts = torch.tensor([[0.04, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.08]])

    def refine_fn(R, t):  # wherever the steps ended, one fixed pose per particle
        return R_star.expand(4, 3, 3), t_star + shifts

    R, t = initial_particles(4, config, diffusion, gen)
    noise = step_noise(4, config, gen)
    out = langevin(score, lambda R, t: t[:, None, :], R, t, noise, torch.zeros(4, dtype=torch.long), config,
                   diffusion, refine_fn=refine_fn)
    torch.testing.assert_close(out.t, t_star + shifts)
    torch.testing.assert_close(out.z_o, (t_star + shifts)[:, None, :])
    assert torch.argsort(out.rank_key).tolist() == [1, 2, 0, 3]
    torch.testing.assert_close(out.rank_key, denoising_error(score, lambda R, t: t[:, None, :], out.R, out.t,
                                                             noise[config.steps:], config, diffusion))


def test_ranking_draws_are_shared_by_the_particles_of_a_group():
    config = SamplerConfig(steps=7, rank_units="denoising", rank_times=(0.1, 0.3), rank_draws=2)
    noise = step_noise(5, config, torch.Generator().manual_seed(1))
    assert noise.shape == (7 + 4, 5, 6)
    assert not torch.equal(noise[0, 0], noise[0, 1])  # Langevin noise is per particle
    torch.testing.assert_close(noise[7:], noise[7:, :1].expand(-1, 5, -1))
    assert step_noise(5, SamplerConfig(steps=7, rank_units="score"), torch.Generator()).shape == (7, 5, 6)


def test_distinct_poses_stand_in_within_a_request_only():
    """Poses within the tolerance share the first one's stand-in, in their own request only; a
    pose off by more in one rotation entry, or in another request, stands for itself."""
    from model.inference.sampler import distinct_poses

    R = random_rotation(1, torch.Generator().manual_seed(3)).expand(6, 3, 3).clone()
    t = torch.tensor([[0.1, 0.2, 0.3]]).expand(6, 3).clone()
    t[1, 2] += 5e-5  # the same pose as 0, to the tolerance
    R[2, 0, 1] += 3e-4  # not
    t[4, 0] -= 5e-5  # the same as 0 and 1, but in request 1, with 5
    rows, index = distinct_poses(R, t, torch.tensor([0, 0, 0, 0, 1, 1]), 1e-4)
    assert rows.tolist() == [0, 2, 4]
    assert rows[index].tolist() == [0, 0, 2, 0, 4, 4]
    rows, _ = distinct_poses(R, t, torch.zeros(6, dtype=torch.long), 0.0)
    assert rows.tolist() == [0, 1, 2, 4]  # 3 and 5 repeat 0 to the bit
    rows, index = distinct_poses(R[:0], t[:0], torch.zeros(0, dtype=torch.long), 1e-4)
    assert rows.tolist() == index.tolist() == []


def test_the_ranking_scores_each_distinct_pose_once_and_gives_its_keys_to_the_rest():
    """rank_distinct scores only the stand-ins of poses that agree to the tolerance, and each
    particle gets its stand-in's keys and latent: the keys rank_moved gives all particles, where
    those that repeat a pose get the same keys to float rounding."""
    from model.inference.sampler import rank_distinct, rank_moved

    diffusion = DiffusionConfig(rotation_scale=2.0, translation_scale=0.25)
    config = SamplerConfig(steps=5, rank_times=(0.05, 0.2), rank_draws=3)
    gen = torch.Generator().manual_seed(4)
    R_star, t_star = random_rotation(1, gen), torch.tensor([[0.05, -0.02, 0.03]])
    score = analytic_score(R_star, t_star, diffusion)
    R = random_rotation(3, gen)[[0, 1, 0, 2, 1]]
    t = (t_star + 0.05 * torch.randn(3, 3, generator=gen))[[0, 1, 0, 2, 1]]
    t[2] += 2e-5
    groups = torch.zeros(5, dtype=torch.long)
    noise = step_noise(5, config, gen)[config.steps:]
    scored = []

    def scores_of(rows):
        def score_fn(z_o, R, t, time):
            scored.append(len(R))
            return score(z_o, R, t, time)
        return score_fn

    latent = lambda R, t: t[:, None, :]  # noqa: E731
    key, norm, z_o, _ = rank_distinct(scores_of, lambda rows: latent, R, t, groups, noise, config, diffusion)
    assert scored == [3, 3 * config.rank_noise_rows]  # the final score, then the draws, of 3 poses
    all_key, all_norm, _, _ = rank_moved(score, latent, R, t, noise, config, diffusion)
    torch.testing.assert_close(key, all_key, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(norm, all_norm, rtol=1e-3, atol=1e-5)
    assert key[2] == key[0] and key[4] == key[1]
    torch.testing.assert_close(z_o, t[[0, 1, 0, 3, 1], None, :])
    scored.clear()
    none = SamplerConfig(steps=5, rank_times=(0.05, 0.2), rank_draws=3, rank_same_within=None)
    key_none, _, _, _ = rank_distinct(scores_of, lambda rows: latent, R, t, groups, noise, none, diffusion)
    assert scored == [5, 5 * config.rank_noise_rows]
    torch.testing.assert_close(key_none, all_key)


@pytest.mark.parametrize("bad", [dict(rank_units="radians"), dict(rank_times=()), dict(rank_times=(0.0,)),
                                 dict(rank_draws=0), dict(rank_same_within=-1e-4)])
def test_bad_ranking_settings_are_refused(bad):
    with pytest.raises(ValueError, match="rank_"):
        SamplerConfig(**bad)


def test_particle_norm_step_rule_is_the_papers_two_over_the_squared_norm_per_particle():
    """Algorithm 1's α = 2 / ‖s‖², each particle by its own score: a step of 2 / ‖s‖ along s."""
    diffusion = DiffusionConfig()
    config = SamplerConfig(steps=1, step_rule="particle_norm", step_scale=2.0, noise_free_steps=1, rank_units="score")
    scores = torch.tensor([[4.0, 0, 0, 0, 0, 0], [0, 0.5, 0, 0, 0, 0], [3.0, 0, 4.0, 0, 0, 0]])
    out = langevin(lambda z_o, R, t, time: scores, lambda R, t: t[:, None], torch.eye(3).expand(3, 3, 3),
                   torch.zeros(3, 3), torch.zeros(1, 3, 6), torch.zeros(3, dtype=torch.long), config, diffusion)
    expected = 2.0 * scores[:, :3] / scores.pow(2).sum(-1, keepdim=True)
    torch.testing.assert_close(out.t, expected)  # 0.5, 4.0 and (0.24, 0, 0.32): unlike per group
    torch.testing.assert_close(out.score_norm, scores.norm(dim=-1))
    torch.testing.assert_close(out.rank_key, out.score_norm)  # rank_units='score': the paper's ranking


def test_paper_preset_draws_wrapped_normal_rotations_at_the_prior_scale():
    """Exp(ε), ε ~ N(0, std(1)² I): the rotation angle is the norm of a 3-D normal of that std
    (below π; wrapped beyond), not the uniform distribution's."""
    from model.network.diffusion import noise_scales
    from model.inference.sampler import PAPER

    diffusion = DiffusionConfig()  # the paper's: rotation std(1) ≈ 0.74 rad
    std = float(noise_scales(torch.tensor([1.0]), diffusion)[0, 3])
    R, _ = initial_particles(20000, PAPER, diffusion, torch.Generator().manual_seed(0))
    angle = rotation_angle(R, torch.eye(3))
    # The norm of N(0, std² I₃) has mean std·2·sqrt(2/π); the uniform rotation's mean angle is π/2 + 2/π.
    assert float(angle.mean()) == pytest.approx(std * 2 * math.sqrt(2 / math.pi), rel=0.03)
    uniform, _ = initial_particles(20000, SamplerConfig(), diffusion, torch.Generator().manual_seed(0))
    assert float(rotation_angle(uniform, torch.eye(3)).mean()) == pytest.approx(math.pi / 2 + 2 / math.pi, rel=0.03)


def test_at_k_above_one_the_refined_poses_are_rendered_again():
    """ICP moves the poses off the last render; the latent that ranks them (and is returned) is
    rendered at the refined poses, not moved from a render whose visible set is stale."""
    diffusion = DiffusionConfig()
    config = SamplerConfig(steps=4, render_interval=3, noise_free_steps=4, rank_units="denoising",
                           rank_times=(0.1,), rank_draws=1)
    rendered = []

    def latent_fn(R, t):  # a latent that is not equivariant, so a moved one differs from a render
        rendered.append(t.clone())
        return torch.cat([t[:, None, :], t[:, None, :] ** 2 + 1.0], dim=1)

    moved_to = torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.2, 0.0]])
    out = langevin(lambda z_o, R, t, time: torch.zeros(len(t), 6), latent_fn, torch.eye(3).expand(2, 3, 3),
                   torch.zeros(2, 3), torch.zeros(5, 2, 6), torch.zeros(2, dtype=torch.long), config, diffusion,
                   refine_fn=lambda R, t: (R, moved_to))
    assert out.encodes == 4 // 3 + 1 + 1 == len(rendered)
    torch.testing.assert_close(rendered[-1], moved_to)
    torch.testing.assert_close(out.z_o, latent_fn(out.R, moved_to))


def test_presets_set_their_full_search_steps():
    from model.inference.pipeline import pipeline

    assert pipeline("default").steps == InferenceParams().steps == 25
    assert pipeline("paper").steps == 100  # the paper's standard inference configuration
    assert pipeline("paper", sampler="noise_scale=0.1").steps == 100


def test_icp_settings_apply_where_icp_is_on():
    from model.inference.pipeline import pipeline

    assert pipeline("default", icp="iterations=5").refine.iterations == 5
    assert pipeline("paper", icp="iterations=5").refine is None  # the paper's method has no ICP
    assert pipeline("paper", refine=True, icp="iterations=5").refine.iterations == 5
    with pytest.raises(ValueError, match="iteratons"):
        pipeline(icp="iteratons=5")
    # A boolean setting reads true/false/1/0 (not Python's bool('false'), which is True), else says which.
    assert pipeline(icp="compiled=false").refine.compiled is False
    assert pipeline(icp="flips_before_icp=1,compiled=True").refine.flips_before_icp is True
    with pytest.raises(ValueError, match="setting compiled: 'no' is not a bool"):
        pipeline(icp="compiled=no")
    # 'none' is None only for a setting that may be None.
    assert pipeline(sampler="rank_same_within=none").sampler.rank_same_within is None
    assert pipeline(sampler="rank_same_within=1e-3").sampler.rank_same_within == 1e-3
    with pytest.raises(ValueError, match="setting steps: 'none' is not a int"):
        pipeline(sampler="steps=none")


def test_the_second_look_is_on_in_the_default_pipeline_only_unless_set():
    from model.inference.pipeline import pipeline

    assert pipeline("default").second_look is not None and pipeline("paper").second_look is None
    assert pipeline("default", second_look=False).second_look is None
    assert pipeline("paper", second_look=True).second_look is not None
