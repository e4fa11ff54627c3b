"""What an estimate takes and gives: the request (scene cloud, object cloud, parameters, warm start,
depth image) and the result (ranked hypotheses, their modes, what the estimate cost).

The estimator (:mod:`model.inference.estimator`) speaks these: metres in the camera frame and
numpy arrays. The network's unit and scene-centred frame stay inside the stages.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.data.objects import ObjectModel, is_coarse, object_cloud
from model.data.pointcloud import CameraIntrinsics, backproject
from model.data.shape_symmetry import FreeAxis, NearSymmetries
from model.inference.modes import ModeShape
from model.inference.pipeline import PRESETS
from model.inference.selection import RULES
from model.inference.verify import DepthView


@dataclass(frozen=True)
class InferenceParams:
    particles: int = 20
    steps: int = PRESETS["default"].steps
    render_interval: int = 1
    selection: str = "joint"
    num_hypotheses: int = 0  # 0 returns every particle
    seed: int = 0

    def __post_init__(self):
        for name in ("particles", "steps", "render_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.num_hypotheses < 0:
            raise ValueError(f"num_hypotheses must be ≥ 0, got {self.num_hypotheses}")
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
    def of(cls, model: ObjectModel, max_points: int, near: NearSymmetries | None = None) -> "ObjectCloud":
        """The cloud :func:`~model.data.objects.object_cloud` samples from a mesh, its source the
        mesh's digest: the same mesh finds the same latent table on any CPU, though the samples'
        last bits differ between CPUs. ``near``: the mesh's near-symmetries, found now where None
        (:meth:`ModeShape.of`)."""
        points, normals = object_cloud(model, max_points)
        # A coarse mesh's samples come from its surface, no longer its face centroids: a key of
        # their own, so that no table of the centroids is reused.
        drawn = "/surface" if is_coarse(model, max_points) else ""
        return cls(points, normals, source=f"{model.digest}/{max_points}{drawn}", shape=ModeShape.of(model, near))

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
    the rest (:func:`~model.inference.sampler.warm_particles`). ``tracking``: a track's warm start,
    which ``PoseEstimator(light_warm_starts=True)`` refines lightly and gives no second look;
    ``False`` for the second look of a frame's boxes, which starts from its first look's poses but
    is refined as a full search is. ``scene_sample``: how many points of the scene cloud the warm
    start draws, encodes and fits (None: the model's ``cloud.points``, as a full search does)."""

    R: np.ndarray
    t: np.ndarray
    start_time: float
    steps: int
    others: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    tracking: bool = True
    scene_sample: int | None = None

    def __post_init__(self):
        if not 0.0 < self.start_time <= 1.0:
            raise ValueError(f"warm start start_time must be in (0, 1], got {self.start_time}")
        if self.steps < 1:
            raise ValueError(f"warm start steps must be ≥ 1, got {self.steps}")
        if self.scene_sample is not None and self.scene_sample < 1:
            raise ValueError(f"warm start scene_sample must be ≥ 1 or None, got {self.scene_sample}")

    @property
    def poses(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The pose and the others, ``[(R (3, 3), t (3,))]`` metres, the pose first."""
        return [(self.R, self.t), *self.others]


@dataclass(frozen=True)
class BoxRegion:
    """What a box query's box may hold: ``candidates (C, 3)`` camera-frame metres, every point of
    the box that the box segmentation did not rule out (:mod:`model.inference.boxes`), before the
    frame's boxes shared them out; ``first (C,)`` bool, those the request's own cloud holds;
    ``frame``, a key the frame's other box queries share."""

    candidates: np.ndarray
    first: np.ndarray
    frame: int

    @classmethod
    def of(cls, depth_m: np.ndarray, candidates: np.ndarray, first: np.ndarray, intrinsics: CameraIntrinsics,
           frame: int) -> BoxRegion:
        """From the box's candidate pixels and those of the request's cloud (each (H, W) bool, the
        second within the first, all with depth) of ``depth_m (H, W)`` m."""
        return cls(backproject(depth_m, candidates, intrinsics), first[candidates], frame)


@dataclass
class EstimationRequest:
    """``scene_points (P, 3)``: the object's observed surface in the camera frame, metres.
    ``view``: the depth image it was cut from, which lets the ranking check each pose against
    what the camera saw around the object (:mod:`model.inference.verify`); ``None`` ranks by the model alone.
    ``region``: for an object sent as a box, what the box may hold: the second look then chooses
    among those points, with the frame's other boxes (:mod:`model.inference.second_look`)."""

    scene_points: np.ndarray
    obj: ObjectCloud
    params: InferenceParams = field(default_factory=InferenceParams)
    warm_start: WarmStart | None = None
    view: DepthView | None = None
    region: BoxRegion | None = None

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
    # The particle this one is a twin of, built by turning it (model.inference.twins), or None.
    twin_of: int | None = None


@dataclass(frozen=True)
class PoseMode:
    """A group of near-identical hypotheses (:mod:`model.inference.modes`)."""

    hypothesis: Hypothesis  # the mode's pose: its best-ranked particle
    support: int  # particles in the mode
    indistinguishable_from: tuple[int, ...]  # indices in EstimationResult.modes of the modes that fit as well
    # Object frame: every turn of the pose about it fits the depth as well (the shape's free axis), or None.
    free_axis: FreeAxis | None = None
    left_out: int = 0  # modes indistinguishable from this one that a cut (first_modes) left out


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
    # Every particle's pose grouped into modes, best first: a response keeps as many as its request asks.
    modes: list[PoseMode] = field(default_factory=list)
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

    def after_first_look(self, first: "EstimationResult", dropped: float, whole_cloud_fit: float) -> None:
        """Make this second look's result the request's answer: it adds the first look's time and
        encodes to its own, and records the share of the cloud it ``dropped`` and its best pose's
        fit on the whole cloud, metres (:mod:`model.inference.second_look`)."""
        self._add_costs(first)
        self.second_look_dropped = dropped
        self.whole_cloud_fit = whole_cloud_fit

    def after_second_look(self, second: "EstimationResult") -> None:
        """Keep this first estimate as the request's answer over its ``second`` look
        (:func:`model.inference.second_look.first_stands`): it adds the second look's time and
        encodes to its own."""
        self._add_costs(second)

    def _add_costs(self, other: "EstimationResult") -> None:
        """Add the time, stage times and encodes of the ``other`` look at the same request."""
        self.seconds += other.seconds
        self.stage_seconds = {k: self.stage_seconds.get(k, 0.0) + other.stage_seconds.get(k, 0.0)
                              for k in self.stage_seconds | other.stage_seconds}
        self.object_encodes += other.object_encodes
