"""Annealed Langevin dynamics over a batch of pose particles, with rendering interval k.

Particles of several independent problems ("groups": requests) move together in one batch. At
step ``l`` (times ``t_l`` from ``t_max`` down to ``t_min``) every particle takes
``Δ = α_l s_l + sqrt(2 α_l)·η·n``, applied as ``t ← t + Δ_t`` and ``R ← R Exp(Δ_ω)`` (the score's
rotation part is body-frame, matching the right perturbation used in training), with no noise in
the last few steps.

The object latent is re-rendered and re-encoded every k-th step. In between it is moved with the
particle: the SE(3)-equivariant latent satisfies ``z_o(H) = R L + t`` for the object-frame latent
``L = H_ref⁻¹ z_o(H_ref)`` of the last render, exact while the visible point set is unchanged
(``docs/design.md``, "The exact k-step latent update"). The object is rendered once more after
the last update, which is schedule step ``L``, so the number of object encodes is ``⌊L / k⌋ + 1``.

An optional refinement (``refine_fn``: ICP onto the depth, :mod:`model.inference.refine`) then moves the
final particles, and their latent is taken again at the moved poses: rendered anew, at every k, so
that no latent of a pose ICP has left ranks it (one more encode).
The particles are ranked by score (``rank_units``) where they are returned: by the norm of a final
score at ``rank_time`` (``t_min`` by default), as the paper does, or by the network's denoising
error at the final pose, which tells a right mode from a wrong one where the final score, near
zero at both, cannot. At k = 1 its ``T·K`` noisy draws are rendered too (``T·K`` more encodes); at
k > 1 they are moved from the last render. The final score norm is returned whatever ranks.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import torch

from model.network.config import DiffusionConfig
from model.network.diffusion import noise_scales, perturb
from model.se3 import random_rotation, so3_exp, transform_points
from model.network.score_net import to_hypothesis_frame
from model.inference.selection import ranking_norm

# (R (P,3,3), t (P,3)) -> object latent z_o (P, D, 3): render the object at each pose and encode it.
LatentFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# (z_o (P,D,3), R, t, time (P,)) -> score (P, 6); or n·P rows, n copies of the particles one after
# another (the denoising ranking scores all its draws at once).
ScoreFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
# (R, t) -> (R, t): final particles moved before ranking.
RefineFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
# (R, t, noise (rank_noise_rows, P, 6)) -> (rank_key (P,), score_norm (P,), z_o (P, D, 3), renders):
# the ranking of the refined particles, rank_moved's by default.
RankFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]]
# (R, t, time (P,), alpha (P, 6), coef (P, 6), noise (P, 6)) -> (R, t): one whole Langevin step of
# the sigma2 rule (latent, score and langevin_update), whose step size needs no score:
# model.inference.step_graph.
StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                  tuple[torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class SamplerConfig:
    """``step_rule='sigma2'`` is annealed Langevin's ``α = γ·std(t)²`` per dimension (so a step
    moves a fraction γ of the way to the mode; γ = 1 is Tweedie's denoising step, straight to the
    posterior mean, and γ ≥ 2 diverges); ``'particle_norm'`` is the paper's Algorithm 1,
    ``α = γ / ‖s_p‖²`` per particle (γ = 2 there); ``'score_norm'`` is the paper's code,
    ``α = γ / mean_p ‖s_p‖²`` per group (γ = 0.48 there). ``noise_scale`` η is 0.01 in the paper.
    ``init_rotation='wrapped_normal'`` is the paper's ``Exp(ε)``, ``ε ~ N(0, std(t_max)² I)``.
    The defaults are chosen on validation for ranking after ICP and the depth check
    (:mod:`model.inference.verify`): η = 1 spreads the particles over more modes (best of 20 after ICP on
    eval_hemi: 97.4% at η = 0.5, 98.8% at η = 1), ICP pulls each onto the depth, and the denoising
    error at small times (τ ≤ 0.1, the refined poses being precise), weighed by the depth check,
    tells the right one apart. Without the depth check η = 0.5 ranks best (η = 1 ranks no better
    by score, and far worse by latent); without ICP, η = 0.3 and
    ``rank_times=(0.05, 0.1, 0.2, 0.3)``. Paper sampler and ranking:
    :data:`PAPER` (``--preset paper``)."""

    steps: int = 100
    render_interval: int = 1
    step_rule: Literal["sigma2", "particle_norm", "score_norm"] = "sigma2"
    step_scale: float = 1.0
    noise_scale: float = 1.0
    noise_free_steps: int = 5
    init_rotation: Literal["uniform", "wrapped_normal"] = "uniform"
    # Diffusion time of the final score that ranks the particles (0: the schedule's last, t_min).
    rank_time: float = 0.0
    # What ranks by score: the norm of the final score (the paper), the norm of the score times
    # the noise std per dimension (the predicted noise in standard units, which weighs rotation
    # and translation alike whatever the diffusion's scales), or the denoising error: the DSM loss
    # of the network at the final pose, averaged over ``rank_draws`` noise draws at each of
    # ``rank_times``, a Monte-Carlo bound on the pose's negative log-likelihood under the model.
    rank_units: Literal["score", "noise", "denoising"] = "denoising"
    rank_times: tuple[float, ...] = (0.02, 0.05, 0.1)
    # Chosen with the default pipeline's 25 steps (model.inference.pipeline; docs/evaluation.md,
    # "Which data chose each default").
    rank_draws: int = 2
    # Particles of one request whose poses agree to within this (every rotation-matrix entry, and
    # the translation in network units) after ICP are ranked once (rank_distinct): ICP pulls many
    # onto one pose, and the ranking's draws are the same for all of a request's particles, so
    # their keys would differ only by what so small a move changes. None ranks every particle.
    rank_same_within: float | None = 1e-4

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps must be ≥ 1, got {self.steps}")
        if self.step_rule not in ("sigma2", "particle_norm", "score_norm"):
            raise ValueError(f"step_rule must be 'sigma2', 'particle_norm' or 'score_norm', got '{self.step_rule}'")
        if self.init_rotation not in ("uniform", "wrapped_normal"):
            raise ValueError(f"init_rotation must be 'uniform' or 'wrapped_normal', got '{self.init_rotation}'")
        if self.render_interval < 1:
            raise ValueError(f"render_interval must be ≥ 1, got {self.render_interval}")
        if not 0.0 <= self.rank_time <= 1.0:
            raise ValueError(f"rank_time must be in [0, 1], got {self.rank_time}")
        if self.rank_units not in ("score", "noise", "denoising"):
            raise ValueError(f"rank_units must be 'score', 'noise' or 'denoising', got '{self.rank_units}'")
        if self.rank_draws < 1 or not self.rank_times or not all(0.0 < x <= 1.0 for x in self.rank_times):
            raise ValueError(f"rank_times must be in (0, 1] and rank_draws ≥ 1, got {self.rank_times}, {self.rank_draws}")
        if self.rank_same_within is not None and not self.rank_same_within >= 0.0:
            raise ValueError(f"rank_same_within must be ≥ 0 or None, got {self.rank_same_within}")

    @property
    def rank_noise_rows(self) -> int:
        """Noise draws the denoising ranking takes per particle (0 for the other units)."""
        return len(self.rank_times) * self.rank_draws if self.rank_units == "denoising" else 0


# The paper's sampler and ranking (Algorithm 1 and §Particle selection): per-particle step
# α = 2/‖s‖², Langevin noise 0.01, none in the last 5 steps, wrapped-normal initial rotations,
# particles ranked by the final score norm.
PAPER = SamplerConfig(step_rule="particle_norm", step_scale=2.0, noise_scale=0.01, noise_free_steps=5,
                      init_rotation="wrapped_normal", rank_units="score", rank_time=0.0)


@dataclass
class SamplerResult:
    """Final particles and what was measured at them (network frame)."""

    R: torch.Tensor  # (P, 3, 3)
    t: torch.Tensor  # (P, 3)
    rank_key: torch.Tensor  # (P,) what ranks by score, smallest first (SamplerConfig.rank_units)
    score_norm: torch.Tensor  # (P,) ‖s‖ of the final score at rank_time (t_min by default)
    z_o: torch.Tensor  # (P, D, 3) object latent at the final pose
    encodes: int  # number of object render+encode calls
    seconds: dict[str, float]  # wall time of the stages: 'steps', 'refine' (ICP), 'ranking'


def clock(device: torch.device) -> float:
    """``time.perf_counter()`` once the device's queued work is done (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def initial_particles(
    n: int, config: SamplerConfig, diffusion: DiffusionConfig, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Particles from the prior at ``t_max``, around the origin (the scene centroid).
    ``-> R (n, 3, 3), t (n, 3)``."""
    std = noise_scales(torch.tensor([diffusion.t_max]), diffusion)[0]
    t = torch.randn(n, 3, generator=generator) * std[:3]
    if config.init_rotation == "uniform":
        R = random_rotation(n, generator)
    else:
        R = so3_exp(std[3:] * torch.randn(n, 3, generator=generator))
    return R, t


def warm_particles(
    n: int, poses: list[tuple[np.ndarray, np.ndarray]], centroid: torch.Tensor, unit_m: float,
    diffusion: DiffusionConfig, generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Particles of a warm start: copies of ``poses`` ``[(R (3, 3), t (3,))]`` (metres, camera
    frame, the first pose first) forward-noised to ``t_max``, in network units about the scene
    ``centroid (3,)``. Each pose after the first takes one particle, for at most ``n // 2`` of
    them; the first takes the rest. ``-> R (n, 3, 3), t (n, 3)``."""
    poses = poses[: n // 2 + 1]
    pick = torch.cat([torch.zeros(n - len(poses) + 1, dtype=torch.long), torch.arange(1, len(poses))])
    R_prior = torch.as_tensor(np.stack([R for R, _ in poses]), dtype=torch.float32)[pick]
    t_prior = torch.as_tensor(np.stack([t for _, t in poses]), dtype=torch.float32)[pick] / unit_m - centroid
    R, t, _ = perturb(R_prior, t_prior, torch.full((n,), diffusion.t_max), diffusion, generator)
    return R, t


def step_noise(
    n: int, config: SamplerConfig, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Standard-normal noise, drawn up front so a group's trajectory depends only on its own
    generator: one row per Langevin step, then the denoising ranking's draws, which are the same
    for every particle of the group (common random numbers: the particles' errors then differ by
    their poses, not by their luck). ``-> (steps + config.rank_noise_rows, n, 6)``."""
    steps = torch.randn(config.steps, n, 6, generator=generator)
    ranking = torch.randn(config.rank_noise_rows, 1, 6, generator=generator).expand(-1, n, 6)
    return torch.cat([steps, ranking])


def langevin(
    score_fn: ScoreFn,
    latent_fn: LatentFn,
    R: torch.Tensor,
    t: torch.Tensor,
    noise: torch.Tensor,
    groups: torch.Tensor,
    config: SamplerConfig,
    diffusion: DiffusionConfig,
    refine_fn: RefineFn | None = None,
    step_fn: StepFn | None = None,
    rank_fn: RankFn | None = None,
) -> SamplerResult:
    """Run the sampler.

    Args:
        score_fn, latent_fn: the model, see :data:`ScoreFn` and :data:`LatentFn`.
        R, t: ``(P, 3, 3)``, ``(P, 3)`` initial particles.
        noise: ``(steps + config.rank_noise_rows, P, 6)`` standard-normal draws, see :func:`step_noise`.
        groups: ``(P,)`` long, which problem each particle belongs to (0..G−1); the
            ``score_norm`` step size is shared within a group only.
        refine_fn: moves the final particles before they are ranked (ICP onto the depth, see
            :mod:`model.inference.refine`), so the ranking judges the poses that are returned.
        step_fn: takes each step whole, in place of ``latent_fn``, ``score_fn`` and the update
            (:data:`StepFn`); the ``sigma2`` rule at ``render_interval`` 1 only.
        rank_fn: ranks the refined particles in place of :func:`rank_moved` (:data:`RankFn`; the
            engine's :func:`rank_distinct`).
    """
    if step_fn is not None and (config.step_rule != "sigma2" or config.render_interval != 1):
        raise ValueError(f"langevin: a whole-step function takes the sigma2 rule at render interval 1, got "
                         f"'{config.step_rule}' at {config.render_interval}")
    device, dtype = t.device, t.dtype
    P = t.shape[0]
    times = torch.linspace(diffusion.t_max, diffusion.t_min, config.steps, dtype=dtype, device=device)
    n_groups = int(groups.max()) + 1 if P else 0
    encodes = 0
    L_ref = None
    start = clock(device)
    if step_fn is not None:
        # The sigma2 rule's step size depends on the time alone: the schedule's, once, (steps, 6).
        alphas = _step_size(None, times, groups, n_groups, config, diffusion, dtype)
    for step in range(config.steps + 1):
        time = times[min(step, config.steps - 1)].expand(P)
        if step_fn is not None and step < config.steps:
            alpha = alphas[step]
            R, t = step_fn(R, t, time, alpha.expand(P, 6), _noise_coefficient(alpha, step, config).expand(P, 6),
                           noise[step].to(device, dtype))
            continue
        if step % config.render_interval == 0:
            z_o = latent_fn(R, t)
            encodes += 1
            L_ref = to_hypothesis_frame(z_o, R, t)
        else:
            z_o = transform_points(R, t, L_ref)
        if step == config.steps:
            break
        s = score_fn(z_o, R, t, time)
        alpha = _step_size(s, time, groups, n_groups, config, diffusion, dtype)
        R, t = langevin_update(R, t, s, alpha, _noise_coefficient(alpha, step, config), noise[step].to(device, dtype))
    seconds = {"steps": clock(device) - start, "refine": 0.0}
    if refine_fn is not None:
        start = clock(device)
        R, t = refine_fn(R, t)
        seconds["refine"] = clock(device) - start
        start = clock(device)
        rank_key, score_norm, z_o, renders = (
            rank_fn(R, t, noise[config.steps:]) if rank_fn is not None
            else rank_moved(score_fn, latent_fn, R, t, noise[config.steps:], config, diffusion))
        encodes += renders
    else:
        start = clock(device)
        draws = DrawLatents(latent_fn, L_ref, config)
        rank_key, score_norm = ranking_keys(score_fn, draws, z_o, R, t, noise[config.steps:], config, diffusion)
        encodes += draws.renders
    seconds["ranking"] = clock(device) - start
    return SamplerResult(R=R, t=t, rank_key=rank_key, score_norm=score_norm, z_o=z_o, encodes=encodes,
                         seconds=seconds)


def rank_moved(score_fn: ScoreFn, latent_fn: LatentFn, R: torch.Tensor, t: torch.Tensor, noise: torch.Tensor,
               config: SamplerConfig, diffusion: DiffusionConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """The ranking keys of poses ``R (P, 3, 3), t (P, 3)`` that left the sampler's last render (ICP
    moved them, or they were built after it: :mod:`model.inference.twins`): rendered anew, since
    the last render's visible set is stale, the ranking's draws then seen as the steps see them
    (rendered at k = 1, moved from that render at k > 1). ``noise (config.rank_noise_rows, P, 6)``.
    ``-> rank_key (P,), score_norm (P,), z_o (P, D, 3), renders``."""
    z_o = latent_fn(R, t)
    draws = DrawLatents(latent_fn, to_hypothesis_frame(z_o, R, t), config)
    rank_key, score_norm = ranking_keys(score_fn, draws, z_o, R, t, noise, config, diffusion)
    return rank_key, score_norm, z_o, 1 + draws.renders


def distinct_poses(R: torch.Tensor, t: torch.Tensor, groups: torch.Tensor, within: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses ``R (P, 3, 3), t (P, 3)`` that stand for the others: each particle's stand-in is
    the first of its group (``groups (P,)``) whose pose agrees with its own to within ``within``
    in every rotation-matrix entry and translation coordinate. ``-> rows (U,)``, the stand-ins,
    ascending; ``index (P,)``, each particle's stand-in as a position in ``rows``.

    Example:
        >>> R = torch.eye(3).expand(4, 3, 3)
        >>> t = torch.tensor([[0.0, 0, 0], [0.0, 0, 1e-6], [0.0, 0, 1], [0.0, 0, 0]])
        >>> rows, index = distinct_poses(R, t, torch.tensor([0, 0, 0, 1]), 1e-4)
        >>> rows.tolist(), index.tolist()
        ([0, 2, 3], [0, 0, 1, 2])
    """
    if not len(t):
        none = torch.zeros(0, dtype=torch.long, device=t.device)
        return none, none
    flat = torch.cat([R.reshape(len(R), 9), t], dim=1)
    close = (torch.cdist(flat, flat, p=float("inf")) <= within) & (groups[:, None] == groups[None])
    order = torch.arange(len(t), device=t.device)
    stand_in = torch.where(close, order[:, None], len(t)).amin(dim=0)  # its own index at the latest
    rows, index = torch.unique(stand_in, return_inverse=True)
    return rows, index


def rank_distinct(scores_of: Callable[[torch.Tensor], ScoreFn], latents_of: Callable[[torch.Tensor], LatentFn],
                  R: torch.Tensor, t: torch.Tensor, groups: torch.Tensor, noise: torch.Tensor, config: SamplerConfig,
                  diffusion: DiffusionConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """:func:`rank_moved` of the distinct poses of ``R (P, 3, 3), t (P, 3)`` alone
    (:func:`distinct_poses` within ``config.rank_same_within``; all of them where that is None),
    each particle taking its stand-in's keys and latent. ICP leaves many of a request's particles
    on one pose, and the ranking's draws are the same for all of them (:func:`step_noise`), so
    their keys would differ only by what so small a move changes. ``scores_of(rows)``,
    ``latents_of(rows)``: the score and latent functions of the particles ``rows (U,)``
    (ascending) alone; ``groups (P,)`` each particle's request; ``noise (config.rank_noise_rows,
    P, 6)``. ``-> rank_key (P,), score_norm (P,), z_o (P, D, 3), renders``."""
    if config.rank_same_within is None:
        rows = index = torch.arange(len(t), device=t.device)
    else:
        rows, index = distinct_poses(R, t, groups, config.rank_same_within)
    key, norm, z_o, renders = rank_moved(scores_of(rows), latents_of(rows), R[rows], t[rows], noise[:, rows.cpu()],
                                         config, diffusion)
    return key[index], norm[index], z_o[index], renders


class DrawLatents:
    """The latents of the ranking's noisy draws, seen as the steps see them: rendered at k = 1
    (``renders`` counts them), else moved from the object-frame latent ``L_ref (P, D, 3)`` of the
    last render. A :data:`LatentFn`."""

    def __init__(self, latent_fn: LatentFn, L_ref: torch.Tensor, config: SamplerConfig):
        self.latent_fn, self.L_ref, self.config = latent_fn, L_ref, config
        self.renders = 0

    def __call__(self, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if self.config.render_interval > 1:
            return transform_points(R, t, self.L_ref)
        self.renders += 1
        return self.latent_fn(R, t)


def ranking_keys(score_fn: ScoreFn, latent_fn: LatentFn, z_o: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                 noise: torch.Tensor, config: SamplerConfig, diffusion: DiffusionConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """What ranks the poses ``R (P, 3, 3), t (P, 3)`` with their latent ``z_o (P, D, 3)`` by score
    (``config.rank_units``), and the final score's norm: ``-> rank_key (P,), score_norm (P,)``.
    ``latent_fn`` gives the denoising ranking's noisy draws their latents; ``noise
    (config.rank_noise_rows, P, 6)`` its draws."""
    final_time = torch.full((len(t),), config.rank_time or diffusion.t_min, dtype=t.dtype, device=t.device)
    s = score_fn(z_o, R, t, final_time)
    if config.rank_units == "denoising":
        rank_key = denoising_error(score_fn, latent_fn, R, t, noise.to(t.device, t.dtype), config, diffusion)
    else:
        rank_key = ranking_norm(s, noise_scales(final_time, diffusion).to(s.dtype), config.rank_units)
    return rank_key, s.norm(dim=-1)


def denoising_error(
    score_fn: ScoreFn, latent_fn: LatentFn, R: torch.Tensor, t: torch.Tensor, noise: torch.Tensor,
    config: SamplerConfig, diffusion: DiffusionConfig,
) -> torch.Tensor:
    """Mean DSM loss ``‖std ⊙ s(H̃, τ) + z‖²`` over ``H̃ = H ∘ noise(τ, z)``, for each draw ``z`` at
    each ``τ`` of ``config.rank_times``. ``R (P,3,3)``, ``t (P,3)``, ``noise (T·K, P, 6)`` -> ``(P,)``.
    Its expectation bounds the pose's negative log-likelihood up to a constant, so it compares
    modes that the final score (zero at every mode) cannot tell apart."""
    P = t.shape[0]
    taus = torch.tensor(config.rank_times, dtype=t.dtype, device=t.device).repeat_interleave(config.rank_draws)
    time = taus[:, None].expand(-1, P).reshape(-1)  # (T·K·P,): draw after draw, each over every particle
    std = noise_scales(time, diffusion).to(t.dtype)
    z = noise.reshape(-1, 6)
    eps = std * z
    R_noisy = R.repeat(len(noise), 1, 1) @ so3_exp(eps[:, 3:])
    t_noisy = t.repeat(len(noise), 1) + eps[:, :3]
    # The latents are taken draw by draw (a latent function sees one row per particle), the scores
    # in one call: the head's weights are then read once for all draws, which on a CPU costs about
    # as much as one draw.
    z_o = torch.cat([latent_fn(Rd, td) for Rd, td in zip(R_noisy.split(P), t_noisy.split(P))])
    f = score_fn(z_o, R_noisy, t_noisy, time) * std
    return (f + z).pow(2).sum(-1).reshape(len(noise), P).mean(0)


def langevin_update(R: torch.Tensor, t: torch.Tensor, s: torch.Tensor, alpha: torch.Tensor, coef: torch.Tensor,
                    noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One Langevin move of the particles ``R (P, 3, 3), t (P, 3)`` by their score ``s (P, 6)``:
    ``Δ = α ⊙ s + c ⊙ n`` with the step size ``alpha``, the noise's coefficient ``coef`` and the
    draw ``noise``, all ``(P, 6)``; ``t + Δ_t``, ``R Exp(Δ_ω)``. ``-> R, t``."""
    delta = alpha * s + coef * noise
    return R @ so3_exp(delta[:, 3:]), t + delta[:, :3]


def _noise_coefficient(alpha: torch.Tensor, step: int, config: SamplerConfig) -> torch.Tensor:
    """``sqrt(2 α)·η`` of Langevin's noise at ``step``, zero in the last noise-free steps, of the
    step size ``alpha`` (P, 6) or (6,)."""
    if step < config.steps - config.noise_free_steps:
        return torch.sqrt(2.0 * alpha) * config.noise_scale
    return torch.zeros_like(alpha)


def _step_size(
    s: torch.Tensor | None, time: torch.Tensor, groups: torch.Tensor, n_groups: int, config: SamplerConfig,
    diffusion: DiffusionConfig, dtype: torch.dtype,
) -> torch.Tensor:
    """``α (P, 6)`` for the step rule, one row a ``time (P,)``; ``s`` may be ``None`` for the sigma2
    rule, which needs no score (and then takes any times: the whole schedule's at once)."""
    if config.step_rule == "sigma2":
        return config.step_scale * noise_scales(time, diffusion).to(dtype) ** 2
    if config.step_rule == "particle_norm":
        return (config.step_scale / s.pow(2).sum(-1).clamp_min(1e-12))[:, None].expand(-1, 6)
    norm_sum = torch.zeros(n_groups, dtype=s.dtype, device=s.device).index_add_(0, groups, s.norm(dim=-1))
    mean_norm = norm_sum / torch.bincount(groups, minlength=n_groups).to(s.dtype)
    return (config.step_scale / mean_norm.clamp_min(1e-12) ** 2)[groups, None].expand(-1, 6)
