"""The estimation engine: scene cloud + object cloud + parameters in, ranked pose hypotheses out.

This is the API the server, the evaluator and the demo call. It speaks metres in the camera frame
and numpy arrays (:mod:`model.inference.types`); the network's unit and scene-centred frame stay
inside. Requests are batched: the particles of every request with the same schedule (steps, k,
start time) move through one sampler run, and their renders go through the encoder together.

A sampler run's stages, in order (``docs/design.md`` draws them): each request's scene cloud
sampled (:mod:`model.inference.scene_cloud`) -> its initial particles, from the prior or around a
warm start (:mod:`model.inference.sampler`) -> the scene clouds encoded -> the Langevin steps,
the object latents rendered or looked up (:mod:`model.inference.latent_cache`), ending in the ICP
stage (:mod:`model.inference.refine`) -> the ranking keys -> the depth check
(:mod:`model.inference.verify`) -> the ranked hypotheses and their modes
(:mod:`model.inference.hypotheses`). The second look (:mod:`model.inference.second_look`) runs
them again where the first estimate leaves part of the cloud unexplained.

Every random draw of a request (scene subsampling, initial particles, Langevin noise) comes
from a generator seeded by that request's own seed, so a result does not depend on which other
requests shared its batch, up to float rounding: batched matrix products round differently for
another batch size, and the Langevin steps amplify it (docs/service.md#memory-under-load).
"""
from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch

from model.inference.encoding import Encoder
from model.inference.hypotheses import first_mode_poses, pose_modes, ranked_hypotheses
from model.inference.latent_cache import (DirectionGrid, LatentCacheConfig, LatentTable, PackedTables, direction_grid,
                                          posed_latents, with_shipped_tables)
from model.inference.modes import ModeConfig
from model.inference.nearest import FieldPack
from model.inference.objects import ObjectStore, padded_clouds
from model.inference.pipeline import Pipeline
from model.inference.refine import IcpBatch, RefineConfig, refine_batch, run_starts
from model.inference.render import partial_render
from model.inference.residual import residual, residuals_by_run
from model.inference import twins
from model.inference.sampler import (LatentFn, SamplerConfig, SamplerResult, ScoreFn, clock, initial_particles, langevin,
                                     rank_distinct, step_noise, warm_particles)
from model.inference.scene_cloud import scene_sample
from model.inference.schedule import by_schedule
from model.inference.second_look import (SecondLookConfig, first_stands, second_cloud_in_metres,
                                         shared_clouds_in_metres)
from model.inference.selection import latent_distance
from model.inference.step_graph import StepGraph
from model.inference.types import SCORE_KEY_KINDS, EstimationRequest, EstimationResult, Hypothesis, ObjectCloud, WarmStart
from model.inference.verify import VerifyConfig, violations_by_image
from model.network.checkpoint import load_checkpoint
from model.network.config import DiffusionConfig, ModelConfig
from model.network.score_model import ScoreModel


RUNTIMES = ("auto", "torch", "onnxruntime")


def bf16_is_fast(device: str | torch.device) -> bool:
    """Whether bf16 autocast speeds the encoder up on ``device``: on a GPU, and on a CPU with AMX or
    AVX-512 bf16 instructions. Elsewhere it is emulated: on 2 cores of an AMD EPYC without
    AVX-512, a latent table took 2.7× as long under bf16 as in fp32."""
    if torch.device(device).type != "cpu":
        return True
    try:
        flags = {f for line in open("/proc/cpuinfo") if line.startswith("flags") for f in line.split(":", 1)[1].split()}
    except OSError:
        return False
    return bool(flags & {"amx_bf16", "avx512_bf16"})


class PoseEstimator:
    """Runs batched particle inference with a trained :class:`ScoreModel`.

    Args:
        model: the score model (put into eval mode here).
        device: torch device for the model.
        sampler: defaults for everything :class:`~model.inference.types.InferenceParams` does not
            set (step rule, noise).
        bf16: encode under bf16 autocast (fast on AMX CPUs and on GPUs; ~1 % latent error).
        encoder_batch: clouds per encoder call; small batches are faster on CPU (memory-bound).
        compile: ``torch.compile`` the encoder (about 3× on CPU after a ~30 s first call per shape).
        latent_cache: look object latents up in per-object tables (:mod:`model.inference.latent_cache`)
            instead of rendering and encoding them: every step sees a fresh latent, as k = 1 does,
            and ``render_interval`` is ignored. ``None`` renders every k-th step.
        refine: ICP every final particle onto the observed cloud (:mod:`model.inference.refine`), try the
            best-fitting ones of each request turned half a turn (``flips``), and refine the few
            that fit best once more on all the points (``polish``), before
            the ranking, which then judges the refined poses. ``None`` returns the sampler's own
            poses (the paper's output; then ``noise_scale=0.3, rank_times=(0.05, 0.1, 0.2, 0.3)``
            rank best, see :class:`SamplerConfig`).
        verify: weigh either rule's ranking key by the free-space violation of each pose, for
            requests that carry their depth image (:mod:`model.inference.verify`). ``None`` ranks by the
            model alone.
        second_look: estimate again on the points the first estimate's best poses explain, where
            it leaves enough of the cloud unexplained (:mod:`model.inference.second_look`). ``None``
            answers with the first estimate.
        modes: the tolerances by which the ranked particles are grouped into modes, and modes
            told indistinguishable (:mod:`model.inference.modes`).
        light_warm_starts: a warm start (tracking) leaves out the polish and the second look, and
            refines its particles and their half turns in one ICP pass
            (``RefineConfig.flips_before_icp``): its particles start around the last frame's
            modes, refined by then, and a lost track falls back to a full search with both.
        runtime: what takes the latent cache's Langevin steps: ``'onnxruntime'``, the step traced
            into one graph (:mod:`model.inference.step_graph`, CPU only), or ``'torch'``, eager;
            ``'auto'`` is ``'onnxruntime'`` on a CPU with a latent cache, else ``'torch'``. Steps of
            another rule than ``sigma2`` (``--preset paper``) are eager either way.
    """

    def __init__(
        self,
        model: ScoreModel,
        device: str | torch.device = "cpu",
        sampler: SamplerConfig = SamplerConfig(),
        bf16: bool = False,
        encoder_batch: int = 8,
        compile: bool = False,
        latent_cache: LatentCacheConfig | None = None,
        refine: RefineConfig | None = RefineConfig(),
        verify: VerifyConfig | None = VerifyConfig(),
        second_look: SecondLookConfig | None = None,
        modes: ModeConfig = ModeConfig(),
        light_warm_starts: bool = False,
        runtime: str = "auto",
    ):
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got '{runtime}'")
        self.device = torch.device(device)
        if runtime == "onnxruntime" and (self.device.type != "cpu" or latent_cache is None):
            raise ValueError("runtime 'onnxruntime' takes the latent cache's steps on a CPU: "
                             f"device '{self.device}', latent cache {'on' if latent_cache else 'off'}")
        self.model = model.to(self.device).eval()
        self._paired_heads = self.model.score_net.paired_heads()
        self.sampler = sampler
        self.encoder = Encoder.of(self.model, self.device, bf16, encoder_batch, compile)
        self.object_encodes = 0  # running count, for tests and metrics
        self.refine = refine
        self.verify = verify
        self.second_look = second_look
        self.modes = modes
        self.light_warm_starts = light_warm_starts
        # What is prepared once per object: its samples' fields and latent table.
        self.objects = ObjectStore(self.model, self.config.cloud, self.device, self.encoder, bf16, latent_cache)
        self.runtime = ("onnxruntime" if self.device.type == "cpu" and latent_cache is not None else "torch"
                             ) if runtime == "auto" else runtime
        self._step_graphs: dict[tuple[int, int], StepGraph] = {}

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def latent_cache(self) -> LatentCacheConfig | None:
        return self.objects.latent_cache

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", **kwargs) -> "PoseEstimator":
        """The checkpoint's model; a latent cache also reads the tables shipped beside it."""
        model, _ = load_checkpoint(path)
        kwargs["latent_cache"] = with_shipped_tables(kwargs.get("latent_cache"), path)
        return cls(model, device=device, **kwargs)

    def step_graph(self, grid: DirectionGrid, neighbours: int) -> StepGraph:
        """The step graph of this model and ``grid`` (:mod:`model.inference.step_graph`), traced
        on first use (:meth:`warm_up` does), and again whenever the weights have changed since."""
        key = (len(grid.directions), neighbours)
        graph = self._step_graphs.get(key)
        if graph is None or not graph.current(self.model):
            graph = self._step_graphs[key] = StepGraph(self.model, grid, neighbours)
        return graph

    # -- encoder --------------------------------------------------------------------------------
    @property
    def encoder_batch(self) -> int:
        return self.encoder.batch

    def encode(self, clouds: torch.Tensor, scene: bool = False) -> torch.Tensor:
        """Network-frame clouds ``(B, N, 3) -> (B, D, 3)`` float32: object renders, or observed
        scene clouds where ``scene`` (the model's scene encoder, where it has one)."""
        return self.encoder(clouds, scene)

    def warm_up(self) -> None:
        """What a first request would otherwise pay for: a compiled encoder compiled for every chunk
        size it meets (:meth:`Encoder.warm_up`), and the step graph traced
        (:mod:`model.inference.step_graph`)."""
        self.encoder.warm_up()
        cache = self.latent_cache
        if self.runtime == "onnxruntime" and cache is not None:
            self.step_graph(direction_grid(cache.directions, self.device), cache.neighbours)

    # -- settings and objects -------------------------------------------------------------------
    def with_latent_cache(self, config: LatentCacheConfig | None) -> "PoseEstimator":
        """This estimator (same model, compiled encoder and object fields) with another
        latent-cache setting."""
        other = copy.copy(self)
        other.objects = self.objects.with_latent_cache(config)
        return other

    def with_pipeline(self, pipeline: Pipeline) -> "PoseEstimator":
        """This estimator (same model, encoder and tables) with another sampler, ICP, depth check
        and second look."""
        other = copy.copy(self)
        other.sampler, other.refine, other.verify = pipeline.sampler, pipeline.refine, pipeline.verify
        other.second_look = pipeline.second_look
        return other

    @torch.inference_mode()
    def prepare(self, obj: ObjectCloud) -> LatentTable:
        """The object's latent table: from memory, from the disk cache, or encoded now (about
        ``directions`` encoder passes), its distance field and, where ICP is on, its nearest-point
        field (:mod:`model.inference.objects`). A no-op cost after the first call per object."""
        samples = self.objects.samples(obj)
        self.objects.field(samples)
        if self.refine is not None and self.refine.match == "lookup":
            self.objects.nearest(samples)
        return self.objects.table(samples)

    def table_key(self, obj: ObjectCloud) -> str:
        """The cache key of the object's table under this estimator's weights and cache settings."""
        return self.objects.table_key(self.objects.samples(obj))

    # -- estimation -----------------------------------------------------------------------------
    def estimate(self, request: EstimationRequest) -> EstimationResult:
        return self.estimate_batch([request])[0]

    @torch.inference_mode()
    def estimate_batch(self, requests: list[EstimationRequest]) -> list[EstimationResult]:
        """Estimate every request (:meth:`estimate_once`). With a second look, the requests whose
        first estimate leaves part of the cloud unexplained run again, together, on the rest of
        their clouds."""
        results = self.estimate_once(requests)
        for res in results:
            res.whole_cloud_fit = res.best.fit_residual
        if self.second_look is None:
            return results
        again, where = self._shared_second_looks(requests, results)
        for i, (req, res) in enumerate(zip(requests, results)):
            if self._light(req) or req.region is not None:
                continue
            keep = second_cloud_in_metres(self.second_look, self.objects.field(self.objects.samples(req.obj)),
                                          np.asarray(req.scene_points), *self._best_poses(res),
                                          self.config.cloud.unit_m, self.device)
            if keep is not None:
                again.append(dataclasses.replace(req, scene_points=np.asarray(req.scene_points)[keep]))
                where.append((i, 1.0 - float(keep.mean())))
        for (i, dropped), second, res in zip(where, again, self.estimate_once(again) if again else []):
            if requests[i].region is not None and first_stands(
                    self.second_look, *self.cloud_fits(second, [results[i].best, res.best])):
                results[i].after_second_look(res)
                continue
            res.after_first_look(results[i], dropped, self.whole_cloud_fit(requests[i], res.best))
            results[i] = res
        return results

    def _light(self, request: EstimationRequest) -> bool:
        """A track's light warm start: no second look."""
        return request.warm_start is not None and request.warm_start.tracking and self.light_warm_starts

    def _best_poses(self, result: EstimationResult) -> tuple[np.ndarray, np.ndarray]:
        """The first estimate's best poses, those the second look reads: ``R (K, 3, 3), t (K, 3)``."""
        best = result.hypotheses[: self.second_look.top]
        return np.stack([h.R for h in best]), np.stack([h.t for h in best])

    def _shared_second_looks(self, requests: list[EstimationRequest], results: list[EstimationResult]
                             ) -> tuple[list[EstimationRequest], list[tuple[int, float]]]:
        """The second look of the box queries (:func:`second_look.shared_clouds`), each frame's
        together: the requests to run again, and for each its index and the share of its box's
        candidates left out."""
        frames: dict[int, list[int]] = {}
        for i, req in enumerate(requests):
            if req.region is not None and not self._light(req):
                frames.setdefault(req.region.frame, []).append(i)
        again, where = [], []
        for members in frames.values():
            regions = [requests[i].region for i in members]
            kept = shared_clouds_in_metres(
                self.second_look, [self.objects.field(self.objects.samples(requests[i].obj)) for i in members],
                [r.candidates for r in regions], [self._best_poses(results[i]) for i in members],
                [r.first for r in regions], self.config.cloud.unit_m, self.device)
            for i, region, keep in zip(members, regions, kept):
                if keep is not None:
                    again.append(dataclasses.replace(requests[i], scene_points=region.candidates[keep],
                                                     warm_start=self._from_first(requests[i], results[i])))
                    where.append((i, 1.0 - float(keep.mean())))
        return again, where

    def _from_first(self, request: EstimationRequest, first: EstimationResult) -> WarmStart | None:
        """Where the shared second look starts: around the first estimate's best pose and the
        first poses of its other modes (``second_look.shared_start_time``), or None: a full search.
        Not a track's warm start: refined in full whatever ``light_warm_starts`` says."""
        start = self.second_look.shared_start_time
        if start is None:
            return None
        best = first.best
        others = tuple((m.hypothesis.R, m.hypothesis.t) for m in first.modes[1:3])
        return WarmStart(best.R, best.t, start, max(1, math.ceil(start * request.params.steps)), others, tracking=False)

    def whole_cloud_fit(self, request: EstimationRequest, h: Hypothesis) -> float:
        """The fit residual (metres) of ``h`` on the request's whole cloud, sampled as its estimate
        samples it: for a request without a second look, ``h.fit_residual`` itself."""
        return self.cloud_fits(request, [h])[0]

    def cloud_fits(self, request: EstimationRequest, hs: list[Hypothesis]) -> list[float]:
        """:meth:`whole_cloud_fit` of each of ``hs``, on one sample of the request's cloud."""
        unit = self.config.cloud.unit_m
        _, scene, centroid = scene_sample(request.scene_points, request.params.seed, self.config.cloud.points, unit)
        scene, centroid = scene.to(self.device), centroid.to(self.device)
        R = torch.as_tensor(np.stack([h.R for h in hs]), dtype=torch.float32, device=self.device)
        t = torch.as_tensor(np.stack([h.t for h in hs]), dtype=torch.float32, device=self.device) / unit - centroid
        fits = residual(self.objects.field(self.objects.samples(request.obj)), scene, R, t)
        return [float(f) * unit for f in fits]

    @torch.inference_mode()
    def estimate_once(self, requests: list[EstimationRequest]) -> list[EstimationResult]:
        """Estimate every request without a second look; those with the same schedule (steps, k,
        start time) share one sampler run."""
        results: list[EstimationResult | None] = [None] * len(requests)
        for schedule, indices in by_schedule(requests, self.latent_cache is not None,
                                             self.config.diffusion.t_max).items():
            start = time.perf_counter()
            outputs = self._run([requests[i] for i in indices], schedule.sampler(self.sampler),
                                schedule.diffusion(self.config.diffusion),
                                schedule.refine(self.refine, self.light_warm_starts),
                                schedule.scene_sample or self.config.cloud.points)
            seconds = time.perf_counter() - start
            for i, out in zip(indices, outputs):
                out.seconds = seconds
                results[i] = out
        return results  # type: ignore[return-value]

    def _run(
        self, requests: list[EstimationRequest], sampler: SamplerConfig, diffusion: DiffusionConfig,
        refine: RefineConfig | None, sample_size: int,
    ) -> list[EstimationResult]:
        """One sampler run of ``requests``, which share its schedule: the stages in order, on
        ``sample_size`` points of each scene cloud."""
        cloud, dev = self.config.cloud, self.device
        unit = cloud.unit_m
        # Sample the scenes, then the initial particles and the Langevin noise, from each request's seed.
        scenes, centroids, R0, t0, noise = [], [], [], [], []
        for req in requests:
            gen, scene, centroid = scene_sample(req.scene_points, req.params.seed, sample_size, unit)
            n, ws = req.params.particles, req.warm_start
            R, t = (initial_particles(n, sampler, diffusion, gen) if ws is None
                    else warm_particles(n, ws.poses, centroid, unit, diffusion, gen))
            scenes.append(scene)
            centroids.append(centroid)
            R0.append(R)
            t0.append(t)
            noise.append(step_noise(n, sampler, gen))
        counts = [req.params.particles for req in requests]
        groups = torch.cat([torch.full((n,), g, dtype=torch.long) for g, n in enumerate(counts)]).to(dev)
        centroid_t = torch.stack(centroids).to(dev)
        # Encode the scenes.
        start = clock(dev)
        scene_batch = torch.stack(scenes).to(dev)  # (G, N, 3)
        z_s = self.encode(scene_batch, scene=True)[groups]  # (P, D, 3)
        encode_s = clock(dev) - start

        objects = [self.objects.samples(req.obj) for req in requests]
        fields = [self.objects.field(s) for s in objects]
        tables = [self.objects.table(s) for s in objects] if self.latent_cache is not None else None
        cameras = [-c for c in centroid_t]  # the camera centre in each scene-centred frame
        particle_cameras = -centroid_t[groups]
        # Every particle's own object cloud, padded to one size, so that ICP and the depth check
        # run once for the whole batch instead of once per request.
        clouds = (padded_clouds([(s.points, s.normals) for s in objects])
                  if refine is not None or self.verify is not None else None)

        def latents_of(rows: torch.Tensor | None) -> LatentFn:
            """The latent function of the particles ``rows`` (ascending; all where None)."""
            sizes = counts if rows is None else torch.bincount(groups[rows], minlength=len(requests)).tolist()
            row_cameras = particle_cameras if rows is None else particle_cameras[rows]

            def latent_fn(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                if tables is not None:
                    return posed_latents(tables, R, t, row_cameras, sizes)
                renders = [
                    partial_render(s.points, s.normals, Rg, tg, cloud.points, camera=cam.expand(len(tg), 3))
                    for s, Rg, tg, cam in zip(objects, R.split(sizes), t.split(sizes), cameras) if len(tg)
                ]
                self.object_encodes += 1
                return self.encode(torch.cat(renders))
            return latent_fn

        def scores_of(rows: torch.Tensor | None) -> ScoreFn:
            """The score function of the particles ``rows`` (all where None)."""
            z_rows = z_s if rows is None else z_s[rows]

            def score_fn(z_o, R, t, time):
                scene = z_rows if len(R) == len(z_rows) else z_rows.repeat(len(R) // len(z_rows), 1, 1)
                return self.model.score(scene, z_o, R, t, time, self._paired_heads)
            return score_fn

        pack = FieldPack.of([self.objects.nearest(s) for s in objects]) if refine is not None else None
        icp_batch = (IcpBatch(scene_batch, clouds[0], clouds[1], [s.points for s in objects], fields, pack, groups,
                              particle_cameras, counts) if refine is not None else None)

        step_fn = None
        if tables is not None and self.runtime == "onnxruntime" and sampler.step_rule == "sigma2":
            packed = PackedTables.of(tables, counts)
            step_fn = self.step_graph(packed.grid, packed.neighbours).bind(z_s, particle_cameras, packed)
        # The Langevin steps, ending in the ICP stage, and the ranking keys.
        out = langevin(
            scores_of(None), latents_of(None), torch.cat(R0).to(dev), torch.cat(t0).to(dev),
            torch.cat(noise, dim=1), groups, sampler, diffusion,
            refine_fn=(lambda R, t: refine_batch(icp_batch, R, t, refine)) if refine is not None else None,
            step_fn=step_fn,
            rank_fn=lambda R, t, noise_r: rank_distinct(scores_of, latents_of, R, t, groups, noise_r, sampler, diffusion),
        )
        stages = {"encode": encode_s, "steps": out.seconds["steps"], "icp": out.seconds["refine"],
                  "ranking": out.seconds["ranking"]}
        # Check the poses against the depth, measure their fit, and rank each request's particles.
        checks = self._checks(requests, clouds, fields, scene_batch, groups, counts, out.R, out.t, centroid_t, stages)
        ranked = self._ranked(requests, out, z_s, centroid_t, groups, counts, checks)
        # The twins of the first modes, refined and ranked with the same keys (model.inference.twins).
        built = None
        if refine is not None and refine.twins and any(len(s.twins) for s in objects):
            start = clock(dev)
            starts = run_starts(counts)
            seeds = [[first + h.particle for h in first_mode_poses(hyps, req.obj, self.modes, refine.twins)]
                     for req, hyps, first in zip(requests, ranked, starts)]
            built = twins.plan(out.R, out.t, [[first + h.particle for h in hyps] for hyps, first in zip(ranked, starts)],
                               seeds, [s.twins for s in objects], [s.points for s in objects], refine.twin_reach_deg)
            if len(built.rows):
                rows = built.rows
                R_c, t_c = icp_batch.icp(rows, built.R, built.t, refine)
                if refine.polish:  # as precise as the polished poses they were turned from
                    R_c, t_c = icp_batch.icp(rows, R_c, t_c, refine.polishing())
                rank_c, norm_c, z_c, renders = rank_distinct(
                    lambda r: scores_of(rows[r]), lambda r: latents_of(rows[r]), R_c, t_c, groups[rows],
                    torch.cat(noise, dim=1)[sampler.steps:, rows.cpu()], sampler, diffusion)
                out.R[rows], out.t[rows], out.rank_key[rows], out.score_norm[rows], out.z_o[rows] = (
                    R_c, t_c, rank_c, norm_c, z_c)
                out.encodes += renders
                sizes = torch.bincount(groups[rows], minlength=len(requests)).tolist()
                twin_checks = self._checks(requests, clouds, fields, scene_batch, groups[rows], sizes, R_c, t_c,
                                           centroid_t, stages)
                for g, (first, n) in enumerate(zip(starts, counts)):
                    local = rows[(rows >= first) & (rows < first + n)] - first
                    for full, part in zip(checks, twin_checks):
                        if full[g] is not None and len(local):
                            full[g][local] = part[g]
                stages["twins"] = clock(dev) - start
                ranked = self._ranked(requests, out, z_s, centroid_t, groups, counts, checks, built, refine.twin_better)
        return [EstimationResult(hyps[: req.params.num_hypotheses or len(hyps)], req.params.selection,
                                 SCORE_KEY_KINDS[sampler.rank_units], 0 if tables is not None else out.encodes, 0.0,
                                 stages, modes=pose_modes(hyps, req.obj, self.modes))
                for req, hyps in zip(requests, ranked)]

    def _checks(self, requests: list[EstimationRequest], clouds, fields, scene_batch: torch.Tensor, groups: torch.Tensor,
                counts: list[int], R: torch.Tensor, t: torch.Tensor, centroid_t: torch.Tensor,
                stages: dict[str, float]) -> tuple[list[torch.Tensor | None], list[torch.Tensor]]:
        """Each request's free-space violations (``None`` unchecked) and fit residuals (metres) at
        the poses ``R (C, 3, 3), t (C, 3)`` (network frame; the requests' poses in runs of
        ``counts``, ``groups (C,)`` each one's request): ``-> (violations, residuals)``, a
        ``(counts[g],)`` tensor each. The time goes to ``stages['check']``."""
        unit = self.config.cloud.unit_m
        start = clock(self.device)
        t_cam = (t + centroid_t[groups]) * unit
        views = [req.view if n else None for req, n in zip(requests, counts)]
        violations = ([None] * len(requests) if self.verify is None else
                      violations_by_image(views, clouds[0] * unit, clouds[1], clouds[2], groups, counts, R, t_cam,
                                          self.verify.margin_m))
        residuals = [r * unit for r in residuals_by_run(fields, scene_batch, R, t, counts)]
        stages["check"] = stages.get("check", 0.0) + clock(self.device) - start
        return violations, residuals

    def _ranked(self, requests: list[EstimationRequest], out: SamplerResult, z_s: torch.Tensor, centroid_t: torch.Tensor,
                groups: torch.Tensor, counts: list[int], checks: tuple[list[torch.Tensor | None], list[torch.Tensor]],
                built: twins.TwinPlan | None = None, twin_better: float = 0.0) -> list[list[Hypothesis]]:
        """Each request's particles ranked by its rule (the ``built`` twins below the poses they were
        turned from unless they fit clearly better), with the depth's ``checks`` (:meth:`_checks`)."""
        unit = self.config.cloud.unit_m
        latent_dist = latent_distance(z_s, out.z_o) * unit
        t_cam = (out.t + centroid_t[groups]) * unit
        violations, residuals = checks
        weight = self.verify.weight if self.verify else 0.0
        ranked = []
        for g, (req, first) in enumerate(zip(requests, run_starts(counts))):
            sl = slice(first, first + counts[g])
            ranked.append(ranked_hypotheses(req.params.selection, out.rank_key[sl], out.score_norm[sl], latent_dist[sl],
                                            residuals[g], violations[g], weight, out.R[sl], t_cam[sl],
                                            built.of_request(first, counts[g]) if built is not None else None,
                                            twin_better, self.modes))
        return ranked
