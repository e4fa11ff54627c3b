"""The estimation engine: scene cloud + object cloud + parameters in, ranked pose hypotheses out.

This is the API the server, the evaluator and the demo call. It speaks metres in the camera frame
and numpy arrays; the network's unit and scene-centred frame stay inside. Requests are batched:
the particles of every request with the same (steps, k) move through one sampler run, and their
renders go through the encoder together.

Every random draw of a request (scene subsampling, initial particles, Langevin noise) comes
from a generator seeded by that request's own seed, so a result does not depend on which other
requests shared its batch.
"""
from __future__ import annotations

import copy
import dataclasses
import time
from collections import defaultdict
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.network.checkpoint import load_checkpoint
from model.data.objects import ObjectModel, is_coarse, object_cloud
from model.network.config import DiffusionConfig, ModelConfig
from model.network.diffusion import perturb
from model.inference.latent_cache import (
    LatentCacheConfig, LatentTable, build_table, encoder_digest, load_or_build, posed_latents, table_key,
    with_shipped_tables,
)
from model.inference.modes import ModeConfig, ModeShape, find_modes, first_modes
from model.network.score_model import ScoreModel, encoders
from model.inference.pipeline import PRESETS, Pipeline
from model.inference.render import partial_render
from model.inference.nearest import FieldPack, NearestField, nearest_field
from model.inference.residual import DistanceField, distance_field, residual
from model.inference.second_look import SecondLookConfig, second_cloud
from model.inference.refine import RefineConfig, best_of_each, better_than, half_turns, icp, run_starts, turned
from model.inference.sampler import SamplerConfig, clock, initial_particles, langevin, step_noise
from model.inference.selection import RULES, latent_distance, rank_key
from model.inference.verify import DepthView, VerifyConfig, free_space_violation


@dataclass(frozen=True)
class InferenceParams:
    particles: int = 20
    steps: int = PRESETS["default"].steps
    render_interval: int = 1
    selection: str = "joint"
    num_hypotheses: int = 0  # 0 returns every particle
    seed: int = 0
    max_modes: int = 0  # 0 returns every mode (model.inference.modes)

    def __post_init__(self):
        for name in ("particles", "steps", "render_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        for name in ("num_hypotheses", "max_modes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)}")
        if self.selection not in RULES:
            raise ValueError(f"selection must be one of {RULES}, got '{self.selection}'")


@dataclass(frozen=True)
class ObjectCloud:
    """An object's surface samples in its own frame, metres. ``points, normals (M, 3)``.
    ``source`` names what they were sampled from (:meth:`of`); latent tables are keyed by it where
    it is set, by the samples' bytes where not. ``shape``: its centre, diameter and symmetries, by
    which the particles are grouped into modes (:mod:`model.inference.modes`); ``None`` takes them from the
    samples, without symmetries."""

    points: np.ndarray
    normals: np.ndarray
    source: str = ""
    shape: ModeShape | None = None

    @classmethod
    def of(cls, model: ObjectModel, max_points: int) -> "ObjectCloud":
        """The cloud :func:`~model.data.objects.object_cloud` samples from a mesh, its source the
        mesh's digest: the same mesh finds the same latent table on any CPU, though the samples'
        last bits differ between CPUs."""
        points, normals = object_cloud(model, max_points)
        # Tables of a coarse mesh's face centroids, cached before 2026-12-18, must not be reused.
        drawn = "/surface" if is_coarse(model, max_points) else ""
        return cls(points, normals, source=f"{model.digest}/{max_points}{drawn}", shape=ModeShape.of(model))

    def __post_init__(self):
        for name in ("points", "normals"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
                raise ValueError(f"object {name}: expected shape (M, 3) with M > 0, got {a.shape}")
        if self.points.shape != self.normals.shape:
            raise ValueError(f"object normals: shape {self.normals.shape} differs from points {self.points.shape}")


@dataclass(frozen=True)
class WarmStart:
    """Start the diffusion at ``start_time`` around a known pose ``(R (3, 3), t (3,) m)`` (camera
    frame) and run ``steps`` steps from there, instead of the full search from the prior (tracking:
    the noise level then matches how far the object can have moved since the last frame).
    ``others``: more poses ``(R (3, 3), t (3,))`` the particles start around (the modes the last
    frame could not tell from the first), so that a frame that does tell them apart can switch:
    one particle each, for at most half the particles, in the order given; the first pose takes
    the rest."""

    R: np.ndarray
    t: np.ndarray
    start_time: float
    steps: int
    others: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    def __post_init__(self):
        if not 0.0 < self.start_time <= 1.0:
            raise ValueError(f"warm start start_time must be in (0, 1], got {self.start_time}")
        if self.steps < 1:
            raise ValueError(f"warm start steps must be ≥ 1, got {self.steps}")


@dataclass
class EstimationRequest:
    """``scene_points (P, 3)``: the object's observed surface in the camera frame, metres.
    ``view``: the depth image it was cut from, which lets the ranking check each pose against
    what the camera saw around the object (:mod:`model.inference.verify`); ``None`` ranks by the model alone."""

    scene_points: np.ndarray
    obj: ObjectCloud
    params: InferenceParams = field(default_factory=InferenceParams)
    warm_start: WarmStart | None = None
    view: DepthView | None = None

    def __post_init__(self):
        p = np.asarray(self.scene_points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"scene points: expected shape (P, 3), got {p.shape}")
        if len(p) == 0:
            raise ValueError("scene points: the cloud is empty")
        if not np.isfinite(p).all():
            raise ValueError("scene points: contain NaN or inf")


# What the score rule ranks by, per SamplerConfig.rank_units.
SCORE_KEY_KINDS = {"denoising": "denoising_error", "score": "score_norm", "noise": "noise_norm"}


@dataclass(frozen=True)
class Hypothesis:
    R: np.ndarray  # (3, 3), object -> camera
    t: np.ndarray  # (3,), metres
    score_key: float  # what the score rule ranks by, smaller first (EstimationResult.score_key_kind)
    score_norm: float  # ‖s‖ of the model's final score at the pose (the paper's ranking key)
    latent_distance: float  # mean ‖z_s,i − z_o,i‖, metres
    rank_key: float  # what this hypothesis was sorted by: the rule's key × (1 + weight × free_space_violation)
    rank: int  # 1 is best under the request's selection rule
    particle: int  # index of the particle in the request's draw (rank-independent)
    free_space_violation: float | None = None  # fraction of the posed surface the depth contradicts (model.inference.verify)
    fit_residual: float = 0.0  # observed points to the posed model, capped mean, metres (model.inference.residual)


@dataclass(frozen=True)
class PoseMode:
    """A group of near-identical hypotheses (:mod:`model.inference.modes`)."""

    hypothesis: Hypothesis  # the mode's pose: its best-ranked particle
    support: int  # particles in the mode
    indistinguishable_from: tuple[int, ...]  # indices in EstimationResult.modes of the modes that fit as well


@dataclass
class EstimationResult:
    """``object_encodes`` counts the render-and-encode passes over the request's particles that it
    ran: 0 when the latent cache supplied every object latent, whatever k the request asked."""

    hypotheses: list[Hypothesis]  # best first
    selection: str
    score_key_kind: str  # 'denoising_error', 'score_norm' or 'noise_norm' (SCORE_KEY_KINDS)
    object_encodes: int
    seconds: float
    # Wall time of the batch's stages ('encode' the scenes, 'steps', 'icp', 'ranking', 'check'),
    # shared by the requests of one sampler run, as ``seconds`` is; both runs' where a second
    # look ran.
    stage_seconds: dict[str, float] = field(default_factory=dict)
    # Share of the scene cloud the second look left out (model.inference.second_look); 0.0 where the first
    # estimate stood or there was no second look.
    second_look_dropped: float = 0.0
    # Every particle's pose grouped into modes, best first, at most the request's max_modes
    modes: list[PoseMode] = field(default_factory=list)
    # The poses of every mode indistinguishable from the first, however many modes max_modes kept:
    # what a track keeps alive
    twins: list[Hypothesis] = field(default_factory=list)
    # The best hypothesis's fit residual on the request's whole cloud, metres: its fit_residual,
    # except after a second look, whose residuals are measured on the points it kept. What a
    # track compares from frame to frame (server.tracking.is_lost).
    whole_cloud_fit: float = 0.0

    @property
    def rank_key_kind(self) -> str:
        """What ``Hypothesis.rank_key`` weighs: the score rule's key, the latent distance, or the
        joint rule's sum of both with the fit residual."""
        return {"latent": "latent_distance", "joint": "joint"}.get(self.selection, self.score_key_kind)

    @property
    def best(self) -> Hypothesis:
        return self.hypotheses[0]


def bf16_is_fast(device: str | torch.device) -> bool:
    """Whether bf16 autocast speeds the encoder up on ``device``: on a GPU, and on a CPU with AMX or
    AVX-512 bf16 instructions. Elsewhere it is emulated; measured on 2 cores of an AMD EPYC without
    AVX-512 (2026-12-17), a latent table took 2.7× as long under bf16 as in fp32."""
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
        sampler: defaults for everything :class:`InferenceParams` does not set (step rule, noise).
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
    ):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self._paired_heads = self.model.score_net.paired_heads()
        self.sampler = sampler
        self.bf16 = bf16
        self.encoder_batch = encoder_batch
        self.compiled = compile
        self._encode, self._encode_scene = encoders(self.model, compile)
        self.object_encodes = 0  # running count, for tests and metrics
        self.latent_cache = latent_cache
        self.refine = refine
        self.verify = verify
        self.second_look = second_look
        self.modes = modes
        self.light_warm_starts = light_warm_starts
        self._tables: dict[bytes, LatentTable] = {}  # object cloud bytes -> its table
        self._fields: dict[bytes, DistanceField] = {}  # object cloud bytes -> its distance field
        self._nearest_fields: dict[bytes, NearestField] = {}  # object cloud bytes -> its ICP matches
        self._encoder_hash: str | None = None

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", **kwargs) -> "PoseEstimator":
        """The checkpoint's model; a latent cache also reads the tables shipped beside it."""
        model, _ = load_checkpoint(path)
        kwargs["latent_cache"] = with_shipped_tables(kwargs.get("latent_cache"), path)
        return cls(model, device=device, **kwargs)

    # -- encoder --------------------------------------------------------------------------------
    def encode(self, clouds: torch.Tensor, scene: bool = False) -> torch.Tensor:
        """Network-frame clouds ``(B, N, 3) -> (B, D, 3)`` float32, in chunks: object renders, or
        observed scene clouds where ``scene`` (the model's scene encoder, where it has one)."""
        encode = self._encode_scene if scene else self._encode
        autocast = (
            torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else nullcontext()
        )
        out = []
        with autocast:
            for chunk in clouds.split(self.encoder_batch):
                n = len(chunk)
                if self.compiled and n < self.encoder_batch:
                    # A compiled encoder recompiles for every new batch size: pad a short chunk to
                    # a power of two, so a single scene costs one cloud, not encoder_batch.
                    size = min(self.encoder_batch, 1 << (n - 1).bit_length())
                    chunk = torch.cat([chunk, chunk[:1].expand(size - n, -1, -1)])
                out.append(encode(chunk)[:n].float())
        return torch.cat(out) if out else clouds.new_zeros(0, self.config.encoder.latent_vectors, 3)

    # -- latent cache ---------------------------------------------------------------------------
    def with_latent_cache(self, config: LatentCacheConfig | None) -> "PoseEstimator":
        """This estimator (same model and compiled encoder) with another latent-cache setting."""
        other = copy.copy(self)
        other.latent_cache, other._tables = config, {}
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
        field. A no-op cost after the first call per object."""
        points, normals = self._object_tensors(obj)
        memo = cloud_memo(obj)
        self._field(points, memo)
        if self.refine is not None and self.refine.match == "lookup":
            self._nearest(points, normals, memo)
        return self._table(points, normals, obj.source, memo)

    def _field(self, points: torch.Tensor, memo: bytes) -> DistanceField:
        """The distance field of a network-unit object cloud (:mod:`model.inference.residual`), built once;
        ``memo``: :func:`cloud_memo` of its object."""
        if memo not in self._fields:
            self._fields[memo] = distance_field(points.cpu()).to(points.device)
        return self._fields[memo]

    def _nearest(self, points: torch.Tensor, normals: torch.Tensor, memo: bytes) -> NearestField:
        """The nearest-facing-point field of a network-unit object cloud (:mod:`model.inference.nearest`),
        where ICP reads its matches, built once; ``memo``: :func:`cloud_memo` of its object."""
        if memo not in self._nearest_fields:
            self._nearest_fields[memo] = nearest_field(points.cpu(), normals.cpu()).to(points.device)
        return self._nearest_fields[memo]

    def _table(self, points: torch.Tensor, normals: torch.Tensor, source: str, memo: bytes) -> LatentTable:
        """:meth:`prepare` for the network-unit cloud of :meth:`_object_tensors`; ``memo``:
        :func:`cloud_memo` of its object."""
        if self.latent_cache is None:
            raise RuntimeError("prepare: this estimator has no latent cache configured")
        if memo not in self._tables:
            key = self._table_key(points, normals, source)
            self._tables[memo] = load_or_build(
                key, lambda: build_table(points, normals, self.encode, self.config.cloud.points,
                                         self.config.cloud.unit_m, self.latent_cache), self.latent_cache,
                points.device)  # the tensors' own device ('cuda:0', not 'cuda'): one grid per device
        return self._tables[memo]

    def table_key(self, obj: ObjectCloud) -> str:
        """The cache key of the object's table under this estimator's weights and cache settings."""
        return self._table_key(*self._object_tensors(obj), obj.source)

    def _table_key(self, points: torch.Tensor, normals: torch.Tensor, source: str) -> str:
        if self._encoder_hash is None:
            self._encoder_hash = encoder_digest(self.model)
        return table_key(self._encoder_hash, points, normals, self.latent_cache, self.bf16, source)

    @torch.inference_mode()
    def warm_up_encoder(self) -> None:
        """Encode a batch of every chunk size a compiled encoder meets (powers of two up to
        ``encoder_batch``), so that no request pays for a compilation. No-op when not compiled."""
        size = 1
        while self.compiled and size <= self.encoder_batch:
            gen = torch.Generator().manual_seed(size)
            clouds = torch.randn(size, self.config.cloud.points, 3, generator=gen).to(self.device) * 0.1
            self.encode(clouds)
            if self.model.scene_encoder is not None:
                self.encode(clouds, scene=True)
            size *= 2

    # -- estimation -----------------------------------------------------------------------------
    def estimate(self, request: EstimationRequest) -> EstimationResult:
        return self.estimate_batch([request])[0]

    @torch.inference_mode()
    def estimate_batch(self, requests: list[EstimationRequest]) -> list[EstimationResult]:
        """Estimate every request; those with the same schedule (steps, k, start time) share one
        sampler run. With a second look, the requests whose first estimate leaves part of the
        cloud unexplained run again, together, on the rest of their clouds."""
        results = self._estimate_batch(requests)
        for res in results:
            res.whole_cloud_fit = res.best.fit_residual
        if self.second_look is None:
            return results
        again, where = [], []
        for i, (req, res) in enumerate(zip(requests, results)):
            if req.warm_start is not None and self.light_warm_starts:
                continue
            keep = self._second_cloud(req, res)
            if keep is not None:
                again.append(dataclasses.replace(req, scene_points=np.asarray(req.scene_points)[keep]))
                where.append((i, 1.0 - float(keep.mean())))
        for (i, dropped), res in zip(where, self._estimate_batch(again) if again else []):
            first = results[i]
            res.seconds += first.seconds
            res.stage_seconds = {k: v + first.stage_seconds.get(k, 0.0) for k, v in res.stage_seconds.items()}
            res.object_encodes += first.object_encodes
            res.second_look_dropped = dropped
            res.whole_cloud_fit = self._whole_cloud_fit(requests[i], res.best)
            results[i] = res
        return results

    def _whole_cloud_fit(self, request: EstimationRequest, h: Hypothesis) -> float:
        """The fit residual (metres) of ``h`` on the request's whole cloud, sampled as its estimate
        samples it: for a request without a second look, ``h.fit_residual`` itself."""
        unit = self.config.cloud.unit_m
        points, _ = self._object_tensors(request.obj)
        _, scene, centroid = self._scene_sample(request)
        scene, centroid = scene.to(self.device), centroid.to(self.device)
        R = torch.as_tensor(h.R, dtype=torch.float32, device=self.device)[None]
        t = torch.as_tensor(h.t, dtype=torch.float32, device=self.device)[None] / unit - centroid
        return float(residual(self._field(points, cloud_memo(request.obj)), scene, R, t)[0]) * unit

    def _scene_sample(self, request: EstimationRequest) -> tuple[torch.Generator, torch.Tensor, torch.Tensor]:
        """The request's scene cloud as its estimate sees it: ``cloud.points`` of its points drawn
        from its seed, network units, centred ``(N, 3)``, their centroid ``(3,)`` (CPU), and the
        generator, which goes on to draw the request's particles."""
        gen = torch.Generator().manual_seed(request.params.seed)
        scene = sample_cloud(torch.as_tensor(np.asarray(request.scene_points), dtype=torch.float32),
                             self.config.cloud.points, gen) / self.config.cloud.unit_m
        centroid = scene.mean(0)
        return gen, scene - centroid, centroid

    def _second_cloud(self, request: EstimationRequest, result: EstimationResult) -> np.ndarray | None:
        """:func:`~model.inference.second_look.second_cloud` for one request and its first estimate."""
        unit = self.config.cloud.unit_m
        points, _ = self._object_tensors(request.obj)
        best = result.hypotheses[: self.second_look.top]
        R = torch.as_tensor(np.stack([h.R for h in best]), dtype=torch.float32, device=self.device)
        t = torch.as_tensor(np.stack([h.t for h in best]), dtype=torch.float32, device=self.device) / unit
        scene = torch.as_tensor(np.asarray(request.scene_points), dtype=torch.float32, device=self.device) / unit
        return second_cloud(self.second_look, self._field(points, cloud_memo(request.obj)), scene, R, t)

    def _estimate_batch(self, requests: list[EstimationRequest]) -> list[EstimationResult]:
        results: list[EstimationResult | None] = [None] * len(requests)
        # A warm start never shares a run with a full search: a light one refines otherwise.
        by_schedule: dict[tuple[int, int, float, bool], list[int]] = defaultdict(list)
        for i, r in enumerate(requests):
            ws = r.warm_start
            k = 1 if self.latent_cache else r.params.render_interval
            key = (ws.steps, k, ws.start_time, True) if ws else (r.params.steps, k, self.config.diffusion.t_max, False)
            by_schedule[key].append(i)
        for (steps, k, start_time, warm), indices in by_schedule.items():
            start = time.perf_counter()
            sampler = dataclasses.replace(self.sampler, steps=steps, render_interval=k)
            diffusion = dataclasses.replace(self.config.diffusion, t_max=start_time)
            refine = self.refine
            if refine is not None and self.light_warm_starts and warm:
                # A lost track's full search, run afterwards, has the polish and both passes.
                refine = dataclasses.replace(refine, polish=0, flips_before_icp=True)
            outputs = self._run([requests[i] for i in indices], sampler, diffusion, refine)
            seconds = time.perf_counter() - start
            for i, out in zip(indices, outputs):
                out.seconds = seconds
                results[i] = out
        return results  # type: ignore[return-value]

    def _run(
        self, requests: list[EstimationRequest], sampler: SamplerConfig, diffusion: DiffusionConfig,
        refine: RefineConfig | None,
    ) -> list[EstimationResult]:
        cfg = self.config
        unit = cfg.cloud.unit_m
        dev = self.device
        scenes, centroids, R0, t0, noise, groups, objects = [], [], [], [], [], [], []
        for g, req in enumerate(requests):
            gen, scene, centroid = self._scene_sample(req)
            scenes.append(scene)
            centroids.append(centroid)
            n = req.params.particles
            if req.warm_start is None:
                R, t = initial_particles(n, sampler, diffusion, gen)
            else:
                # Forward-noised copies of the given poses at the start time.
                ws = req.warm_start
                poses = [(ws.R, ws.t), *ws.others[: n // 2]]
                pick = torch.cat([torch.zeros(n - len(poses) + 1, dtype=torch.long), torch.arange(1, len(poses))])
                R_prior = torch.as_tensor(np.stack([R for R, _ in poses]), dtype=torch.float32)[pick]
                t_prior = torch.as_tensor(np.stack([t for _, t in poses]), dtype=torch.float32)[pick] / unit - centroid
                R, t, _ = perturb(R_prior, t_prior, torch.full((n,), diffusion.t_max), diffusion, gen)
            R0.append(R)
            t0.append(t)
            noise.append(step_noise(req.params.particles, sampler, gen))
            groups.append(torch.full((req.params.particles,), g, dtype=torch.long))
            objects.append(self._object_tensors(req.obj))
        counts = [len(g) for g in groups]
        groups_t = torch.cat(groups).to(dev)
        centroid_t = torch.stack(centroids).to(dev)
        start = clock(dev)
        scene_batch = torch.stack(scenes).to(dev)  # (G, N, 3)
        z_s = self.encode(scene_batch, scene=True)[groups_t]  # (P, D, 3)
        encode_s = clock(dev) - start
        cameras = [-c for c in centroid_t]  # the camera centre in each scene-centred frame

        memos = [cloud_memo(req.obj) for req in requests]
        tables = ([self._table(pts, nrm, req.obj.source, memo)
                   for (pts, nrm), req, memo in zip(objects, requests, memos)] if self.latent_cache else None)
        particle_cameras = -centroid_t[groups_t]
        # Every particle's own object cloud, padded to one size, so that ICP and the depth check
        # run once for the whole batch instead of once per request.
        clouds = padded_clouds(objects) if refine is not None or self.verify is not None else None

        def latent_fn(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            if tables is not None:
                return posed_latents(tables, R, t, particle_cameras, counts)
            renders = [
                partial_render(pts, nrm, Rg, tg, cfg.cloud.points, camera=cam.expand(len(tg), 3))
                for (pts, nrm), Rg, tg, cam in zip(objects, R.split(counts), t.split(counts), cameras)
            ]
            self.object_encodes += 1
            return self.encode(torch.cat(renders))

        def score_fn(z_o, R, t, time):
            scene = z_s if len(R) == len(z_s) else z_s.repeat(len(R) // len(z_s), 1, 1)
            return self.model.score(scene, z_o, R, t, time, self._paired_heads)

        def refine_fn(R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            points, normals, _ = clouds
            pack = FieldPack.of([self._nearest(pts, nrm, memo) for (pts, nrm), memo in zip(objects, memos)])
            if refine.flips and refine.flips_before_icp:
                R, t, fit = self._half_turns_in_one_pass(objects, memos, scene_batch, R, t, counts, groups_t, clouds,
                                                         particle_cameras, pack, refine)
            else:
                R, t = icp(scene_batch[groups_t], points[groups_t], normals[groups_t], R, t, particle_cameras, refine,
                           (pack, groups_t))
                if refine.polish or refine.flips:
                    fit = torch.cat(self._residuals(objects, memos, scene_batch, R, t, counts))
                if refine.flips:
                    R, t, fit = self._half_turns(objects, memos, scene_batch, R, t, fit, counts, groups_t, clouds,
                                                 particle_cameras, pack, refine)
            if refine.polish:
                rows = best_of_each(fit, counts, refine.polish)
                g = groups_t[rows]
                R[rows], t[rows] = icp(scene_batch[g], points[g], normals[g], R[rows], t[rows], particle_cameras[rows],
                                       refine.polishing(), (pack, g))
            return R, t

        out = langevin(
            score_fn, latent_fn, torch.cat(R0).to(dev), torch.cat(t0).to(dev),
            torch.cat(noise, dim=1), groups_t, sampler, diffusion,
            refine_fn=refine_fn if refine is not None else None,
        )
        latent_dist = latent_distance(z_s, out.z_o) * unit
        t_cam = (out.t + centroid_t[groups_t]) * unit
        weight = self.verify.weight if self.verify else 0.0
        start = clock(dev)
        violations = self._violations(requests, groups_t, counts, clouds, out.R, t_cam)
        residuals = [r * unit for r in self._residuals(objects, memos, scene_batch, out.R, out.t, counts)]
        stages = {"encode": encode_s, "steps": out.seconds["steps"], "icp": out.seconds["refine"],
                  "ranking": out.seconds["ranking"], "check": clock(dev) - start}
        results = []
        for g, (req, start) in enumerate(zip(requests, run_starts(counts))):
            sl = slice(start, start + counts[g])
            violation = violations[g]
            rule = req.params.selection
            key = rank_key(rule, out.rank_key[sl], latent_dist[sl], violation, weight, residuals[g])
            order = torch.sort(key, stable=True).indices
            R_g, t_g = out.R[sl].cpu().numpy(), t_cam[sl].cpu().numpy()
            hyps = [
                Hypothesis(
                    R=R_g[i].astype(np.float64), t=t_g[i].astype(np.float64), score_key=float(out.rank_key[sl][i]),
                    score_norm=float(out.score_norm[sl][i]), latent_distance=float(latent_dist[sl][i]),
                    rank_key=float(key[i]), rank=r + 1, particle=i,
                    free_space_violation=None if violation is None else float(violation[i]),
                    fit_residual=float(residuals[g][i]),
                )
                for r, i in enumerate(order.tolist())
            ]
            result = EstimationResult(hyps[: req.params.num_hypotheses or len(hyps)], rule,
                                      SCORE_KEY_KINDS[sampler.rank_units], 0 if tables is not None else out.encodes,
                                      0.0, stages)
            result.modes, result.twins = self._modes(hyps, req)
            results.append(result)
        return results

    def _modes(self, ranked: list[Hypothesis], request: EstimationRequest) -> tuple[list[PoseMode], list[Hypothesis]]:
        """The request's ``ranked`` hypotheses (every particle, best first) grouped into modes, at
        most its ``max_modes``, and the poses of all the modes indistinguishable from the first."""
        checked = ranked[0].free_space_violation is not None
        shape = request.obj.shape or ModeShape.of_points(request.obj.points)
        found = find_modes(np.stack([h.R for h in ranked]), np.stack([h.t for h in ranked]),
                           np.array([h.fit_residual for h in ranked]),
                           np.array([h.free_space_violation for h in ranked]) if checked else None, shape, self.modes)
        kept = [PoseMode(ranked[m.members[0]], m.support, m.indistinguishable_from)
                for m in first_modes(found, request.params.max_modes)]
        return kept, [ranked[found[j].members[0]] for j in found[0].indistinguishable_from]

    def _half_turns(self, objects: list[tuple[torch.Tensor, torch.Tensor]], memos: list[bytes], scenes: torch.Tensor,
                    R: torch.Tensor, t: torch.Tensor, fit: torch.Tensor, counts: list[int], groups: torch.Tensor,
                    clouds: tuple[torch.Tensor, torch.Tensor, torch.Tensor], cameras: torch.Tensor, pack: FieldPack,
                    refine: RefineConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The refined particles ``R (P, 3, 3), t (P, 3)`` with their residuals ``fit (P,)`` after
        the half turns of :class:`~model.inference.refine.RefineConfig` ``flips``: the best-fitting particles
        of each request turned about each principal axis of its object, refined by ICP, and put in
        place of the particles they fit better than."""
        rows, R_c, t_c = self._turned(objects, R, t, fit, counts, groups, refine)
        g = groups[rows]
        points, normals, _ = clouds
        R_c, t_c = icp(scenes[g], points[g], normals[g], R_c, t_c, cameras[rows], refine, (pack, g))
        return self._keep_better(objects, memos, scenes, R, t, fit, counts, g, R_c, t_c)

    def _half_turns_in_one_pass(self, objects: list[tuple[torch.Tensor, torch.Tensor]], memos: list[bytes],
                                scenes: torch.Tensor, R: torch.Tensor, t: torch.Tensor, counts: list[int],
                                groups: torch.Tensor, clouds: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                                cameras: torch.Tensor, pack: FieldPack,
                                refine: RefineConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`_half_turns` of the particles ``R (P, 3, 3), t (P, 3)`` as the sampler leaves them,
        refined together with them in one ICP pass (``RefineConfig.flips_before_icp``). ``-> R, t``
        refined and their residuals ``(P,)``."""
        rows, R_c, t_c = self._turned(objects, R, t, torch.cat(self._residuals(objects, memos, scenes, R, t, counts)),
                                      counts, groups, refine)
        every = torch.cat([torch.arange(len(R), device=R.device), rows])  # the particle each pose comes from
        g = groups[every]
        points, normals, _ = clouds
        R_all, t_all = icp(scenes[g], points[g], normals[g], torch.cat([R, R_c]), torch.cat([t, t_c]), cameras[every],
                           refine, (pack, g))
        n = len(R)
        fit = torch.cat(self._residuals(objects, memos, scenes, R_all[:n], t_all[:n], counts))
        return self._keep_better(objects, memos, scenes, R_all[:n], t_all[:n], fit, counts, groups[rows], R_all[n:],
                                 t_all[n:])

    @staticmethod
    def _turned(objects: list[tuple[torch.Tensor, torch.Tensor]], R: torch.Tensor, t: torch.Tensor, fit: torch.Tensor,
                counts: list[int], groups: torch.Tensor,
                refine: RefineConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ``flips`` best-fitting particles of each request (``fit (P,)``), each turned half a
        turn about each principal axis of its object: ``-> (rows (C,), R_c (C, 3, 3), t_c (C, 3))``,
        ``rows`` the particle each candidate was turned from, request by request."""
        turns = [half_turns(points) for points, _ in objects]
        F_all, c_all = torch.stack([F for F, _ in turns]), torch.stack([c for _, c in turns])  # (G, 3, 3, 3), (G, 3)
        rows = best_of_each(fit, counts, refine.flips).repeat_interleave(3)
        g = groups[rows]
        F, c = F_all[g, torch.arange(3, device=rows.device).repeat(len(rows) // 3)], c_all[g]
        return (rows, *turned(R[rows], t[rows], F, c))

    def _keep_better(self, objects: list[tuple[torch.Tensor, torch.Tensor]], memos: list[bytes], scenes: torch.Tensor,
                     R: torch.Tensor, t: torch.Tensor, fit: torch.Tensor, counts: list[int], g: torch.Tensor,
                     R_c: torch.Tensor, t_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The particles ``R, t`` with residuals ``fit``, each request's worst replaced by its refined
        candidates ``R_c, t_c`` (of the requests ``g (C,)``, request by request) that fit better."""
        sizes = torch.bincount(g, minlength=len(counts)).tolist()
        fit_c = self._residuals(objects, memos, scenes, R_c, t_c, sizes)
        R, t, fit = R.clone(), t.clone(), fit.clone()
        for start, start_c, n, fit_g in zip(run_starts(counts), run_starts(sizes), counts, fit_c):
            out, won = better_than(fit[start:start + n], fit_g)
            R[start + out], t[start + out], fit[start + out] = R_c[start_c + won], t_c[start_c + won], fit_g[won]
        return R, t, fit

    def _residuals(self, objects: list[tuple[torch.Tensor, torch.Tensor]], memos: list[bytes], scenes: torch.Tensor,
                   R: torch.Tensor, t: torch.Tensor, counts: list[int]) -> list[torch.Tensor]:
        """Each request's fit residual ``(P_g,)`` (:func:`~model.inference.residual.residual`, network units) at
        the scene-centred poses ``R (P, 3, 3), t (P, 3)``, its particles in runs of ``counts``;
        ``scenes (G, N, 3)``, ``objects`` and ``memos`` per request."""
        return [residual(self._field(points, memo), scenes[g], R_g, t_g) for g, ((points, _), memo, R_g, t_g)
                in enumerate(zip(objects, memos, R.split(counts), t.split(counts)))]

    def _violations(self, requests: list[EstimationRequest], groups: torch.Tensor, counts: list[int],
                    clouds: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None, R: torch.Tensor,
                    t: torch.Tensor) -> list[torch.Tensor | None]:
        """Each request's free-space violation ``(P_g,)`` at the poses ``R (P, 3, 3), t (P, 3)``
        (camera frame, metres), or ``None`` when not verifying or the request has no depth image.
        The requests that share a depth image (the objects of one frame) are checked in one call.
        ``clouds``: :func:`padded_clouds` of the requests' objects (``None`` when not verifying)."""
        out: list[torch.Tensor | None] = [None] * len(requests)
        if self.verify is None or clouds is None:
            return out
        points, normals, valid = clouds
        starts = run_starts(counts)
        by_image: dict[tuple[int, object], list[int]] = defaultdict(list)
        for g, req in enumerate(requests):
            if req.view is not None:
                by_image[(id(req.view.depth), req.view.intrinsics)].append(g)
        for members in by_image.values():
            rows = torch.cat([torch.arange(starts[g], starts[g] + counts[g], device=R.device) for g in members])
            view = requests[members[0]].view
            depth = torch.as_tensor(view.depth, dtype=torch.float32, device=self.device)
            g_rows = groups[rows]
            f = free_space_violation(points[g_rows] * self.config.cloud.unit_m, normals[g_rows], R[rows], t[rows],
                                     depth, view.intrinsics, self.verify.margin_m, valid=valid[g_rows])
            for g, part in zip(members, f.split([counts[g] for g in members])):
                out[g] = part
        return out

    def _object_tensors(self, obj: ObjectCloud) -> tuple[torch.Tensor, torch.Tensor]:
        """Network-unit object cloud, subsampled to ``cloud.object_points`` in a fixed shuffled
        order (so the render's choice of visible points is the same for every request)."""
        points = torch.as_tensor(obj.points, dtype=torch.float32) / self.config.cloud.unit_m
        normals = torch.as_tensor(obj.normals, dtype=torch.float32)
        order = torch.randperm(len(points), generator=torch.Generator().manual_seed(0))
        order = order[: self.config.cloud.object_points]
        return points[order].to(self.device), normals[order].to(self.device)


def cloud_memo(obj: ObjectCloud) -> bytes:
    """The in-memory key of an object's table and distance field: its cloud's bytes, read from the
    host arrays, so that a request on a GPU copies nothing back to find them."""
    return np.ascontiguousarray(obj.points).tobytes() + np.ascontiguousarray(obj.normals).tobytes()


def padded_clouds(objects: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Object clouds of several sizes ``[(points (M_g, 3), normals (M_g, 3))]`` as one batch: each
    cycled through its own points up to the largest size. ``-> points, normals (G, M, 3)`` and
    ``valid (G, M)``, True on each cloud's first pass. A cycled cloud's first ``k`` points are its
    own first ``k`` (where ``k ≤ M_g``), and its nearest points are its own."""
    size = max(len(p) for p, _ in objects)
    slots = torch.arange(size, device=objects[0][0].device)
    index = [slots % len(p) for p, _ in objects]
    return (torch.stack([p[i] for (p, _), i in zip(objects, index)]),
            torch.stack([n[i] for (_, n), i in zip(objects, index)]),
            torch.stack([slots < len(p) for p, _ in objects]))


def sample_cloud(points: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` points drawn without replacement, padded by random repeats when fewer.
    ``(P, 3) -> (n, 3)``."""
    count = len(points)
    if count == 0:
        raise ValueError("scene points: the cloud is empty")
    order = torch.randperm(count, generator=generator)[:n]
    if count < n:
        order = torch.cat([order, torch.randint(count, (n - count,), generator=generator)])
    return points[order]
