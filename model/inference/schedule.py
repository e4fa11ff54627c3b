"""Which requests share a sampler run: those of the same schedule.

A full search runs the request's ``steps`` from the diffusion's ``t_max``; a warm start (tracking)
its own steps from its start time, on a scene sample of its own size where it gives one. With a
latent cache every step sees a fresh latent, so the render interval is 1 whatever the request asked.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, replace

from model.inference.refine import RefineConfig
from model.inference.sampler import SamplerConfig
from model.inference.types import EstimationRequest
from model.network.config import DiffusionConfig


@dataclass(frozen=True)
class Schedule:
    """``steps`` Langevin steps from ``start_time`` down to ``t_min``, the object rendered every
    ``render_interval`` steps. ``tracking``: a track's warm start (``WarmStart.tracking``), which
    shares a run only with other tracks' warm starts, since a light one refines otherwise
    (:meth:`refine`). ``scene_sample``: the points drawn of each scene cloud (``WarmStart.scene_sample``;
    None: the model's own), one size for the run's scenes to encode together."""

    steps: int
    render_interval: int
    start_time: float
    tracking: bool
    scene_sample: int | None = None

    @classmethod
    def of(cls, request: EstimationRequest, latent_cache: bool, t_max: float) -> "Schedule":
        ws = request.warm_start
        k = 1 if latent_cache else request.params.render_interval
        return (cls(ws.steps, k, ws.start_time, ws.tracking, ws.scene_sample) if ws
                else cls(request.params.steps, k, t_max, False))

    def sampler(self, base: SamplerConfig) -> SamplerConfig:
        return replace(base, steps=self.steps, render_interval=self.render_interval)

    def diffusion(self, base: DiffusionConfig) -> DiffusionConfig:
        return replace(base, t_max=self.start_time)

    def refine(self, base: RefineConfig | None, light_warm_starts: bool) -> RefineConfig | None:
        """``base``; for a track's light warm start, without the polish and with the half turns in
        its one ICP pass (``PoseEstimator(light_warm_starts=...)``)."""
        if base is not None and light_warm_starts and self.tracking:
            # A lost track's full search, run afterwards, has the polish and both passes.
            return replace(base, polish=0, flips_before_icp=True)
        return base


def by_schedule(requests: list[EstimationRequest], latent_cache: bool, t_max: float) -> dict[Schedule, list[int]]:
    """The indices of the requests of each schedule, the schedules in the order they first come."""
    out: dict[Schedule, list[int]] = defaultdict(list)
    for i, request in enumerate(requests):
        out[Schedule.of(request, latent_cache, t_max)].append(i)
    return out
