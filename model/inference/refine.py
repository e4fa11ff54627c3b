"""Depth refinement of pose hypotheses: trimmed point-to-plane ICP against the observed cloud.

Not part of the paper's method, and on by default (``PoseEstimator(refine=None)`` and
``--no-refine`` turn it off). The diffusion's final poses are often in the right basin but a few
millimetres or degrees off, which ADD at 0.1 diameters punishes, and the observed depth pins that
down directly. It runs before the ranking (``langevin(refine_fn=...)``), so the denoising error
ranks the poses that are returned, and it lets the sampler spread its particles wider (more of
them reach the right basin) since each needs only land near a mode.

After every particle's ICP, the two particles of each request that fit the depth best (lowest
fit residual, :mod:`model.inference.residual`) are turned half a turn about each of the object's principal
axes and refined again. A partial view of an object often fits it the wrong way round nearly as
well as the right way (a box, a can, a blob seen from one side), and the particles of a request
tend to fall into one of the two; ICP cannot turn a pose over. Each turned pose takes the place
of a particle that fits worse than it does, the worst first, so the ranking sees both ways round.
Then the few particles of each request that fit best are polished: ICP again, matched against
the whole object cloud and the whole sampled scene. The first pass runs on a sample of both so
that every particle can afford it; the polish gives the poses that can win the ranking the
precision of all the points.

Each iteration matches every observed point ``s`` to its nearest camera-facing model point ``q``
(normal ``m``) at the current pose, drops the pairs farther than ``trim`` times their median
distance (points of an occluder or the mask's edge), and takes one Gauss-Newton step on
``Σ ((q − s)·m)²`` over a left-applied twist: point-to-plane error converges in a few steps on
smooth surfaces, where point-to-point ICP crawls.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import accumulate
from typing import Literal

import torch

from model.inference.icp_loop import icp_lookup
from model.inference.nearest import FieldPack, nearest_points, view_index
from model.inference.render import facing_cosine
from model.inference.residual import DistanceField, residuals_by_run
from model.se3 import so3_exp, transform_points


@dataclass(frozen=True)
class RefineConfig:
    # How each observed point finds its model point: 'lookup' reads it from the object's
    # nearest-point field (model.inference.nearest), O(1) a point on any device; 'search' compares it with
    # every camera-facing model point, exact among them, O(M) a point. model_points,
    # polish_model_points and batch_particles apply to the search only: a lookup reads the whole
    # object cloud and holds no particles × points matrix.
    match: Literal["lookup", "search"] = "lookup"
    # The lookup's iterations on a CPU as one compiled loop (model.inference.icp_loop), in a fifth
    # of the time of torch's operations; False takes them as torch operations, as on a GPU.
    compiled: bool = True
    iterations: int = 10
    trim: float = 2.5  # pairs farther than trim × the median pair distance are dropped
    scene_points: int = 256  # observed points matched (the first of the request's random sample)
    # Object cloud points matched against (the first of its shuffled cloud): 512 scored as 1,024
    # did, in a little more than half the time (docs/evaluation.md, "Which data chose each default").
    model_points: int = 512
    max_turn: float = 0.2  # radians per iteration
    max_shift: float = 0.05  # network units (2.5 cm) per iteration
    # A pose whose step turned and shifted it less than this has settled and stops iterating
    # (radians; network units, 1e-4 = 50 µm): the rest of its steps would move it by less than
    # any metric can see.
    settled_turn: float = 1e-4
    settled_shift: float = 1e-4
    # Particles per nearest-point search. A search holds particles × scene_points × model_points
    # floats (1 MiB a particle at 1,024 model points), and on a CPU small chunks are faster than one
    # large one (docs/evaluation.md, "Which data chose each default"). A GPU wants it large.
    batch_particles: int = 20
    # The polish (module docstring): particles per request, and the points its searches take (the
    # first of the shuffled clouds, as above). 5 particles on 512 scene and 1,024 model points gain
    # on the held-out split, exact and grown masks, for 1.1-1.2x the time a target
    # (docs/evaluation.md, "Which data chose each default"). 0 turns it off.
    polish: int = 5
    polish_iterations: int = 10
    polish_scene_points: int = 512
    polish_model_points: int = 1024
    # The half turns (module docstring): the particles of each request whose half turns are tried.
    # With 2, the best of the 20 particles is right more often on every split, and the joint rule
    # gains most on the held-out splits (docs/evaluation.md, "Which data chose each default"). 0
    # turns them off.
    flips: int = 2
    # Turn the particles as they come from the sampler and refine them and their half turns in one
    # ICP pass, instead of turning the refined particles and refining the turns in a second pass:
    # half the ICP overhead, for warm starts (tracking), whose particles start near their answer.
    flips_before_icp: bool = False
    # Twins by construction (model.inference.twins): the first modes of each request, turned by
    # every near-symmetry of its object's shape, refined and ranked with the rest; twin_reach_deg is
    # how near a particle must be to a twin to count as that twin already. 0 turns them off.
    twins: int = 2
    twin_reach_deg: float = 15.0
    # A twin ranks above the pose it was turned from only where its fit residual is lower by more
    # than this share: at 0.1 one held-out YCB-V target of 371 took a wrong twin, at 0.2 none did,
    # and none was won either way (docs/evaluation.md, "Modes").
    twin_better: float = 0.2

    def __post_init__(self):
        if self.match not in ("lookup", "search"):
            raise ValueError(f"refine match must be 'lookup' or 'search', got '{self.match}'")
        if self.iterations < 1:
            raise ValueError(f"refine iterations must be ≥ 1, got {self.iterations}")
        if self.batch_particles < 1:
            raise ValueError(f"refine batch_particles must be ≥ 1, got {self.batch_particles}")
        if self.scene_points < 3 or self.model_points < 3:
            raise ValueError(f"refine scene_points and model_points must be ≥ 3, got {self.scene_points}, "
                             f"{self.model_points}")
        if not self.trim > 1.0:
            raise ValueError(f"refine trim must be > 1, got {self.trim}")
        if self.flips < 0:
            raise ValueError(f"refine flips must be ≥ 0 particles, got {self.flips}")
        if self.polish < 0:
            raise ValueError(f"refine polish must be ≥ 0 particles, got {self.polish}")
        if self.twins < 0 or not self.twin_reach_deg > 0 or not 0 <= self.twin_better < 1:
            raise ValueError(f"refine twins must be ≥ 0 modes, twin_reach_deg > 0 and twin_better in [0, 1), got "
                             f"{self.twins}, {self.twin_reach_deg}, {self.twin_better}")
        if self.polish and (self.polish_iterations < 1 or self.polish_scene_points < 3 or self.polish_model_points < 3):
            raise ValueError(f"refine polish_iterations must be ≥ 1 and polish_scene_points, polish_model_points ≥ 3, "
                             f"got {self.polish_iterations}, {self.polish_scene_points}, {self.polish_model_points}")

    def polishing(self) -> "RefineConfig":
        """The settings of the polish's ICP."""
        return replace(self, iterations=self.polish_iterations, scene_points=self.polish_scene_points,
                       model_points=self.polish_model_points, polish=0)


def run_starts(counts: list[int]) -> list[int]:
    """Where each run begins when runs of ``counts`` lie one after another (each request's
    particles in a batch).

    Example:
        >>> run_starts([3, 2, 4])
        [0, 3, 5]
    """
    return [0, *accumulate(counts[:-1])]


def best_of_each(key: torch.Tensor, counts: list[int], k: int) -> torch.Tensor:
    """Indices of the ``k`` smallest keys of each request's particles (all of them where a request
    has fewer), the requests' particles lying one after another in ``key (P,)`` in runs of
    ``counts``. ``-> (≤ k × len(counts),)`` long.

    Example:
        >>> best_of_each(torch.tensor([3.0, 1.0, 2.0, 5.0, 4.0]), [3, 2], 2).tolist()
        [1, 2, 4, 3]
    """
    return torch.cat([start + torch.argsort(part, stable=True)[:k]
                      for start, part in zip(run_starts(counts), key.split(counts))]).to(key.device)


def half_turns(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The half turns about the principal axes of an object cloud ``points (M, 3)``, through its
    centroid: ``F (3, 3, 3)`` rotations and the centroid ``c (3,)``, so that ``p -> c + F_i (p − c)``
    turns the object over onto itself where it is symmetric, and elsewhere onto the pose a
    partial view most often mistakes for its own.

    Example:
        >>> box = torch.tensor([[x, y, z] for x in (-2.0, 2) for y in (-1.0, 1) for z in (-0.5, 0.5)])
        >>> F, c = half_turns(box)
        >>> [torch.allclose((c + (box - c) @ f.T).sort(0).values, box.sort(0).values) for f in F]
        [True, True, True]
    """
    c = points.mean(0)
    d = (points - c).double()
    axes = torch.linalg.eigh(d.T @ d).eigenvectors.T.to(points.dtype)  # (3, 3), one axis a row
    F = 2 * axes[:, :, None] * axes[:, None, :] - torch.eye(3, dtype=points.dtype, device=points.device)
    return F, c


def turned(R: torch.Tensor, t: torch.Tensor, F: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses ``R (P, 3, 3), t (P, 3)`` with the object turned by ``F (P, 3, 3)`` about its
    point ``c (P, 3)`` first: ``R F, t + R c − R F c``."""
    RF = R @ F
    return RF, t + ((R - RF) @ c[..., None]).squeeze(-1)


def better_than(fit: torch.Tensor, candidate: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Which of one request's particles, ``fit (P,)`` their residuals, give way to which
    candidates, ``candidate (C,)``: the worst-fitting particle to the best-fitting candidate, the
    next to the next, while the candidate fits better. ``-> (particle indices, candidate indices)``.

    Example:
        >>> better_than(torch.tensor([1.0, 5.0, 3.0]), torch.tensor([4.0, 2.0]))
        (tensor([1]), tensor([1]))
    """
    worst = torch.argsort(fit, descending=True, stable=True)
    best = torch.argsort(candidate, stable=True)
    n = min(len(worst), len(best))
    wins = candidate[best[:n]] < fit[worst[:n]]
    k = int(wins.cumprod(0).sum())
    return worst[:k], best[:k]


@dataclass(frozen=True)
class IcpBatch:
    """One sampler run's particles as the ICP stage reads them, each request's lying one after
    another in runs of ``counts``. Network units, each request's scene-centred frame:
    ``scenes (G, N, 3)`` the requests' sampled scene clouds; ``points, normals (G, M, 3)`` their
    object clouds padded to one size (:func:`~model.inference.objects.padded_clouds`); ``objects``
    each object's own points ``(M_g, 3)``, whose principal axes the half turns turn about;
    ``fields`` each request's distance field (the fit residual) and ``pack`` their nearest-point
    fields; ``groups (P,)`` each particle's request and ``cameras (P, 3)`` its camera centre."""

    scenes: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    objects: list[torch.Tensor]
    fields: list[DistanceField]
    pack: FieldPack
    groups: torch.Tensor
    cameras: torch.Tensor
    counts: list[int]

    def icp(self, rows: torch.Tensor | None, R: torch.Tensor, t: torch.Tensor,
            config: RefineConfig) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`icp` of the poses ``R (C, 3, 3), t (C, 3)`` of the particles ``rows (C,)`` (all of
        them, in order, where ``None``), each against its own request's clouds."""
        g = self.groups if rows is None else self.groups[rows]
        cameras = self.cameras if rows is None else self.cameras[rows]
        return icp(self.scenes[g], self.points[g], self.normals[g], R, t, cameras, config, (self.pack, g))

    def residuals(self, R: torch.Tensor, t: torch.Tensor, counts: list[int]) -> list[torch.Tensor]:
        """Each request's fit residuals ``(C_g,)`` at the poses ``R (C, 3, 3), t (C, 3)``, the
        requests' poses in runs of ``counts`` (:func:`~model.inference.residual.residuals_by_run`)."""
        return residuals_by_run(self.fields, self.scenes, R, t, counts)


def refine_batch(batch: IcpBatch, R: torch.Tensor, t: torch.Tensor,
                 config: RefineConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The ICP stage (module docstring) of a sampler run's final particles ``R (P, 3, 3), t (P, 3)``:
    ICP of every particle, the half turns of the best-fitting ones (:attr:`RefineConfig.flips`,
    before or after that ICP as :attr:`RefineConfig.flips_before_icp` says), and the polish of the
    best-fitting ones after that. ``-> R, t`` refined."""
    if config.flips and config.flips_before_icp:
        R, t, fit = half_turns_in_one_pass(batch, R, t, config)
    else:
        R, t = batch.icp(None, R, t, config)
        if config.polish or config.flips:
            fit = torch.cat(batch.residuals(R, t, batch.counts))
        if config.flips:
            R, t, fit = half_turns_of_refined(batch, R, t, fit, config)
    if config.polish:
        rows = best_of_each(fit, batch.counts, config.polish)
        R[rows], t[rows] = batch.icp(rows, R[rows], t[rows], config.polishing())
    return R, t


def half_turns_of_refined(batch: IcpBatch, R: torch.Tensor, t: torch.Tensor, fit: torch.Tensor,
                          config: RefineConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The refined particles ``R (P, 3, 3), t (P, 3)`` with their residuals ``fit (P,)`` after the
    half turns: the ``flips`` best-fitting particles of each request turned about each principal
    axis of its object, refined by ICP, and put in place of the particles they fit better than."""
    rows, R_c, t_c = turned_candidates(batch, R, t, fit, config.flips)
    R_c, t_c = batch.icp(rows, R_c, t_c, config)
    return keep_better(batch, R, t, fit, batch.groups[rows], R_c, t_c)


def half_turns_in_one_pass(batch: IcpBatch, R: torch.Tensor, t: torch.Tensor,
                           config: RefineConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`half_turns_of_refined` of the particles ``R (P, 3, 3), t (P, 3)`` as the sampler leaves
    them, refined together with them in one ICP pass (``RefineConfig.flips_before_icp``).
    ``-> R, t`` refined and their residuals ``(P,)``."""
    rows, R_c, t_c = turned_candidates(batch, R, t, torch.cat(batch.residuals(R, t, batch.counts)), config.flips)
    every = torch.cat([torch.arange(len(R), device=R.device), rows])  # the particle each pose comes from
    R_all, t_all = batch.icp(every, torch.cat([R, R_c]), torch.cat([t, t_c]), config)
    n = len(R)
    fit = torch.cat(batch.residuals(R_all[:n], t_all[:n], batch.counts))
    return keep_better(batch, R_all[:n], t_all[:n], fit, batch.groups[rows], R_all[n:], t_all[n:])


def turned_candidates(batch: IcpBatch, R: torch.Tensor, t: torch.Tensor, fit: torch.Tensor,
                      flips: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``flips`` best-fitting particles of each request (``fit (P,)``), each turned half a
    turn about each principal axis of its object: ``-> (rows (C,), R_c (C, 3, 3), t_c (C, 3))``,
    ``rows`` the particle each candidate was turned from, request by request."""
    turns = [half_turns(points) for points in batch.objects]
    F_all, c_all = torch.stack([F for F, _ in turns]), torch.stack([c for _, c in turns])  # (G, 3, 3, 3), (G, 3)
    rows = best_of_each(fit, batch.counts, flips).repeat_interleave(3)
    g = batch.groups[rows]
    F, c = F_all[g, torch.arange(3, device=rows.device).repeat(len(rows) // 3)], c_all[g]
    return (rows, *turned(R[rows], t[rows], F, c))


def keep_better(batch: IcpBatch, R: torch.Tensor, t: torch.Tensor, fit: torch.Tensor, g: torch.Tensor,
                R_c: torch.Tensor, t_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The particles ``R (P, 3, 3), t (P, 3)`` with residuals ``fit (P,)``, each request's worst
    replaced by its refined candidates ``R_c (C, 3, 3), t_c (C, 3)`` (of the requests ``g (C,)``,
    request by request) that fit better (:func:`better_than`)."""
    sizes = torch.bincount(g, minlength=len(batch.counts)).tolist()
    fit_c = batch.residuals(R_c, t_c, sizes)
    R, t, fit = R.clone(), t.clone(), fit.clone()
    for start, start_c, n, fit_g in zip(run_starts(batch.counts), run_starts(sizes), batch.counts, fit_c):
        out, won = better_than(fit[start:start + n], fit_g)
        R[start + out], t[start + out], fit[start + out] = R_c[start_c + won], t_c[start_c + won], fit_g[won]
    return R, t, fit


def clamp_norm(x: torch.Tensor, limit: float) -> torch.Tensor:
    """Rows of ``x (B, 3)`` scaled down to norm ``limit`` where longer."""
    norm = x.norm(dim=-1, keepdim=True)
    return x * (limit / norm.clamp_min(limit))


def icp(
    scene: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
    camera: torch.Tensor, config: RefineConfig = RefineConfig(), fields: tuple[FieldPack, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Refine the poses ``R (P, 3, 3), t (P, 3)`` onto their observed clouds.

    ``scene (P, N, 3)`` each pose's observed points and ``camera (P, 3)`` the camera centre, in
    the poses' frame; ``points, normals`` the object cloud, object frame: ``(M, 3)`` for one object,
    or ``(P, M, 3)`` per pose, so that the particles of several requests and objects refine in one
    batch (a cloud padded with repeats of its own points matches as it would unpadded). ``fields``:
    the objects' nearest-point fields (:mod:`model.inference.nearest`) and which of them each pose's is,
    ``(FieldPack, (P,) long)``, needed where ``config.match`` is ``'lookup'``. Returns refined
    ``R, t``.
    """
    if config.match == "lookup" and fields is None:
        raise ValueError("icp: match='lookup' needs the objects' nearest-point fields (model.inference.nearest)")
    if config.match == "lookup" and config.compiled and R.device.type == "cpu":
        return icp_lookup(scene, points, normals, R, t, camera, config, *fields)
    if config.match == "search" and len(R) > config.batch_particles:
        per_pose = points.dim() == 3
        chunks = [icp(scene[i:j], points[i:j] if per_pose else points, normals[i:j] if per_pose else normals,
                      R[i:j], t[i:j], camera[i:j], config)
                  for i, j in ((i, i + config.batch_particles) for i in range(0, len(R), config.batch_particles))]
        return torch.cat([r for r, _ in chunks]), torch.cat([t for _, t in chunks])
    scene = scene[:, : config.scene_points]
    if config.match == "search":
        points, normals = points[..., : config.model_points, :], normals[..., : config.model_points, :]
    if points.dim() == 2:
        points, normals = points.expand(len(R), -1, -1), normals.expand(len(R), -1, -1)
    centre = scene.mean(1, keepdim=True)
    R, t = R.clone(), t.clone()
    # Only the particles still moving iterate: most settle in a few steps, a far-off one may need
    # all of them, and the matching costs in proportion to the particles it serves.
    active = torch.arange(len(R), device=R.device)
    for _ in range(config.iterations):
        if len(active) == 0:
            break
        rows = slice(None) if len(active) == len(R) else active
        if config.match == "lookup":
            pack, which = fields
            q, m = matches_by_lookup(scene[rows], points[rows], normals[rows], R[rows], t[rows], camera[rows], pack,
                                     which[rows])
        else:
            q, m = matches_by_search(scene[rows], points[rows], normals[rows], R[rows], t[rows], camera[rows])
        R_a, t_a, step = icp_step(scene[rows], centre[rows], q, m, R[rows], t[rows], camera[rows], config)
        R[rows], t[rows] = R_a, t_a
        moving = (step[:, :3].norm(dim=-1) > config.settled_turn) | (step[:, 3:].norm(dim=-1) > config.settled_shift)
        active = active[moving]
    return R, t


def matches_by_search(
    scene: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
    camera: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each observed point's nearest camera-facing model point, by exhaustive search:
    ``scene (P, N, 3)``, ``points, normals (P, M, 3)``, ``R (P, 3, 3), t (P, 3), camera (P, 3)`` ->
    the posed points ``q (P, N, 3)`` and their normals ``m (P, N, 3)``."""
    posed, cos = facing_cosine(points, normals, R, t, camera)
    # Squared distances as ‖q‖² − 2 s·q (+‖s‖², the same for a row), back-facing points pushed
    # out of reach: one batched matmul, some 2× faster than cdist and a mask.
    reach = (posed * posed).sum(-1) + (cos > 0).to(posed.dtype) * 1e6
    index = torch.baddbmm(reach[:, None, :], scene, posed.transpose(1, 2), alpha=-2.0).argmin(-1)  # (P, N)
    pick = index[..., None].expand(-1, -1, 3)
    return posed.gather(1, pick), (normals @ R.transpose(1, 2)).gather(1, pick)


def matches_by_lookup(
    scene: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
    camera: torch.Tensor, pack: FieldPack, which: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each observed point's nearest camera-facing model point, read from its object's field
    (:mod:`model.inference.nearest`): O(1) a point where the search is O(M). Shapes as
    :func:`matches_by_search`, ``which (P,)`` long each pose's field in ``pack``."""
    view = view_index(((camera - t)[:, None] @ R)[:, 0])  # R^T (c - t): the camera seen from the object
    index = nearest_points(pack, which, view, (scene - t[:, None]) @ R)  # the points in object coordinates
    pick = index[..., None].expand(-1, -1, 3)
    return transform_points(R, t, points.gather(1, pick)), normals.gather(1, pick) @ R.transpose(1, 2)


def icp_step(
    scene: torch.Tensor, centre: torch.Tensor, q: torch.Tensor, m: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
    camera: torch.Tensor, config: RefineConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One Gauss-Newton step of every pose: ``scene (P, N, 3)`` and its centroid ``centre (P, 1, 3)``,
    each observed point's matched posed model point ``q (P, N, 3)`` and normal ``m (P, N, 3)``,
    ``R (P, 3, 3), t (P, 3), camera (P, 3)`` -> the moved ``R, t`` and the twist taken ``(P, 6)``
    (turn, shift). Pairs farther apart than ``trim`` times the median do not count, nor, where
    most of a pose's pairs face the camera, those whose model point faces away."""
    gap = ((q - scene) ** 2).sum(-1)  # (P, N)
    facing = ((q - camera[:, None]) * m).sum(-1) <= 0
    # A pose far in front of its points, or turned away, meets them with its back: then every
    # pair counts, so that it moves toward them at all; once near, the back-facing ones drop out.
    facing = facing | (facing.sum(-1, keepdim=True) < 0.25 * facing.shape[-1])
    typical = torch.where(facing, gap, torch.full_like(gap, float("nan"))).nanmedian(-1, keepdim=True).values
    weight = (facing & (gap <= config.trim**2 * typical)).to(scene.dtype)
    residual = ((q - scene) * m).sum(-1)  # (P, N)
    # The twist turns about the observed centroid c, so that a turn needs no shift to go with
    # it: d residual / d (ω, v), the normal turning too, is ((s − c)×m, m).
    J = torch.cat([torch.cross(scene - centre, m, dim=-1), m], dim=-1)
    A = (J * weight[..., None]).transpose(1, 2) @ J
    b = (J * (weight * residual)[..., None]).sum(1)
    # Damping holds still what the visible surface does not constrain (a plane's slide, a
    # sphere's spin), and a trust region keeps a far-off start from one wild step.
    diag = A.diagonal(dim1=1, dim2=2)
    A = A + torch.diag_embed(1e-4 * diag + 1e-6 * diag.mean(-1, keepdim=True) + 1e-12)
    step = -torch.linalg.solve(A.double(), b.double()).to(b.dtype)
    step = torch.cat([clamp_norm(step[:, :3], config.max_turn), clamp_norm(step[:, 3:], config.max_shift)], dim=-1)
    turn = so3_exp(step[:, :3])
    R = turn @ R
    t = centre[:, 0] + (turn @ (t - centre[:, 0])[..., None]).squeeze(-1) + step[:, 3:]
    return R, t, step
