"""Streaming as tracking: warm-start the diffusion from the previous frame's pose (GenPose).

A full search starts every particle from the prior at ``t = 1`` and runs the whole schedule.
A warm start instead draws the particles from the forward-noised distribution around a given
pose at a smaller time ``t_start`` (``model.diffusion.perturb``) and runs the schedule from
``t_start`` down to ``t_min`` with fewer steps: the noise level then matches how far the object
can have moved since the last frame, not how far it can be anywhere in the scene.

When the warm start's best score norm exceeds ``lost_score_ratio`` times the score norm that the
track's last full search reached, the track counts as lost and the caller runs a full search.
"""
from __future__ import annotations

import dataclasses
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import torch

from model.diffusion import perturb
from model.engine import EstimationRequest, EstimationResult, Hypothesis, PoseEstimator, sample_cloud
from model.render import partial_render
from model.sampler import SamplerConfig, langevin, step_noise
from model.selection import latent_distance, rank_order


@dataclass(frozen=True)
class WarmStart:
    """Start the diffusion at ``start_time`` around ``(R (3, 3), t (3,) m)``, camera frame."""

    R: np.ndarray
    t: np.ndarray
    start_time: float
    steps: int


@dataclass
class Track:
    """One tracked object of a stream: its last selected pose, and the score norm its last full
    search reached (the yardstick of :func:`is_lost`)."""

    R: np.ndarray
    t: np.ndarray
    reference_score: float


def is_lost(result: EstimationResult, track: Track, lost_score_ratio: float) -> bool:
    return result.best.score_norm > lost_score_ratio * track.reference_score


def warm_start_batch(
    estimator: PoseEstimator, requests: list[EstimationRequest], starts: list[WarmStart]
) -> list[EstimationResult]:
    """Like :meth:`PoseEstimator.estimate_batch`, each request warm-started from its ``start``;
    those with the same (start time, steps, k) share one sampler run."""
    results: list[EstimationResult | None] = [None] * len(requests)
    groups: dict[tuple[float, int, int], list[int]] = defaultdict(list)
    for i, (req, start) in enumerate(zip(requests, starts)):
        groups[(start.start_time, start.steps, req.params.render_interval)].append(i)
    for (start_time, steps, k), indices in groups.items():
        begin = time.perf_counter()
        sampler = dataclasses.replace(estimator.sampler, steps=steps, render_interval=k)
        outputs = _run(estimator, [requests[i] for i in indices], [starts[i] for i in indices], sampler, start_time)
        seconds = time.perf_counter() - begin
        for i, out in zip(indices, outputs):
            out.seconds = seconds
            results[i] = out
    return results  # type: ignore[return-value]


@torch.inference_mode()
def _run(
    estimator: PoseEstimator,
    requests: list[EstimationRequest],
    starts: list[WarmStart],
    sampler: SamplerConfig,
    start_time: float,
) -> list[EstimationResult]:
    # Mirrors PoseEstimator._run except for the initial particles and the schedule's start, and
    # keeps its conventions: network unit and a frame centred on the scene cloud's mean.
    cfg = estimator.config
    diffusion = dataclasses.replace(cfg.diffusion, t_max=start_time)
    unit = cfg.cloud.unit_m
    dev = estimator.device
    scenes, centroids, R0, t0, noise, groups, objects = [], [], [], [], [], [], []
    for g, (req, start) in enumerate(zip(requests, starts)):
        n = req.params.particles
        gen = torch.Generator().manual_seed(req.params.seed)
        scene = sample_cloud(torch.as_tensor(np.asarray(req.scene_points), dtype=torch.float32), cfg.cloud.points, gen) / unit
        centroid = scene.mean(0)
        scenes.append(scene - centroid)
        centroids.append(centroid)
        R_prior = torch.as_tensor(start.R, dtype=torch.float32).expand(n, 3, 3)
        t_prior = (torch.as_tensor(start.t, dtype=torch.float32) / unit - centroid).expand(n, 3)
        R, t, _ = perturb(R_prior, t_prior, torch.full((n,), start_time), diffusion, gen)
        R0.append(R)
        t0.append(t)
        noise.append(step_noise(n, sampler, gen))
        groups.append(torch.full((n,), g, dtype=torch.long))
        objects.append(estimator._object_tensors(req.obj))
    counts = [len(g) for g in groups]
    groups_t = torch.cat(groups).to(dev)
    centroid_t = torch.stack(centroids).to(dev)
    z_s = estimator.encode(torch.stack(scenes).to(dev))[groups_t]
    cameras = [-c for c in centroid_t]

    def latent_fn(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        renders = [
            partial_render(pts, nrm, Rg, tg, cfg.cloud.points, camera=cam.expand(len(tg), 3))
            for (pts, nrm), Rg, tg, cam in zip(objects, R.split(counts), t.split(counts), cameras)
        ]
        estimator.object_encodes += 1
        return estimator.encode(torch.cat(renders))

    def score_fn(z_o, R, t, time):
        return estimator.model.score(z_s, z_o, R, t, time)

    out = langevin(score_fn, latent_fn, torch.cat(R0).to(dev), torch.cat(t0).to(dev),
                   torch.cat(noise, dim=1), groups_t, sampler, diffusion)
    score_norm = out.score.norm(dim=-1)
    latent_dist = latent_distance(z_s, out.z_o) * unit
    t_cam = (out.t + centroid_t[groups_t]) * unit
    results = []
    offset = 0
    for req, count in zip(requests, counts):
        sl = slice(offset, offset + count)
        offset += count
        order = rank_order(req.params.selection, score_norm[sl], latent_dist[sl])
        keep = order[: req.params.num_hypotheses or len(order)]
        R_g, t_g = out.R[sl].cpu().numpy(), t_cam[sl].cpu().numpy()
        hyps = [
            Hypothesis(R=R_g[i].astype(np.float64), t=t_g[i].astype(np.float64),
                       score_norm=float(score_norm[sl][i]), latent_distance=float(latent_dist[sl][i]), rank=r + 1,
                       particle=i)
            for r, i in enumerate(keep.tolist())
        ]
        results.append(EstimationResult(hyps, req.params.selection, out.encodes, 0.0))
    return results
