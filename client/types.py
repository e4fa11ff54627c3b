"""The client's typed values: numpy arrays in, numpy arrays out, metres throughout.

These mirror the protocol's messages (``proto/particlepose/v1/pose_estimator.proto``) without
its wire details: depth and masks are arrays, poses are ``R (3, 3)`` and ``t (3,)``, enums are
short strings, and statuses are :class:`grpc.StatusCode`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import grpc
import numpy as np

DepthUnit = Literal["m", "mm"]
Selection = Literal["score", "latent", "joint"]
# "" when the frame was not tracked (EstimatePose, or a stream without warm start).
# "reset": the frame's image size or intrinsics changed, the track started again with a full search.
TrackingState = Literal["", "initialised", "tracked", "recovered", "reset"]
# What Hypothesis.rank_key is (the proto's RankKeyKind).
RankKeyKind = Literal["", "denoising_error", "score_norm", "noise_norm", "latent_distance", "joint"]


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera in pixels; pixel (u = column, v = row) has its centre at (u, v)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def parse(cls, text: str, width: int, height: int) -> "Intrinsics":
        """From ``"fx,fy,cx,cy"`` and the image size."""
        parts = text.split(",")
        if len(parts) != 4:
            raise ValueError(f"intrinsics: expected 'fx,fy,cx,cy', got {text!r}")
        fx, fy, cx, cy = (float(p) for p in parts)
        return cls(fx, fy, cx, cy, int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        """The 3×3 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Box:
    """A 2D detector's box in pixels: top-left corner (``x`` column, ``y`` row) and size, as BOP's
    ``bbox_visib`` ``[x, y, width, height]``. It may reach outside the image (the server clips
    it); its width and height must be > 0."""

    x: int
    y: int
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("x", "y", "width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"box {name}: expected a whole number of pixels, got {value!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"box: width and height must be > 0, got {self.width} × {self.height}")

    @classmethod
    def parse(cls, text: str) -> "Box":
        """From ``"x,y,width,height"``."""
        parts = text.split(",")
        if len(parts) != 4:
            raise ValueError(f"box: expected 'x,y,width,height', got {text!r}")
        try:
            x, y, width, height = (int(p) for p in parts)
        except ValueError:
            raise ValueError(f"box: expected four whole numbers of pixels, got {text!r}") from None
        return cls(x, y, width, height)


@dataclass(frozen=True)
class ObjectQuery:
    """One object to estimate: its id and where it is, exactly one of its visible ``mask (H, W)``
    (non-zero = object) or a detector's ``box``, which the server segments by depth.
    ``return_mask``: the result carries the mask the server estimated from
    (:attr:`ObjectResult.mask`)."""

    object_id: int
    mask: np.ndarray | None = None
    instance: int = 0
    box: Box | None = None
    return_mask: bool = False

    def __post_init__(self) -> None:
        if self.mask is not None and self.box is not None:
            raise ValueError(f"object {self.object_id}: give mask or box, not both")
        if self.mask is None and self.box is None:
            raise ValueError(f"object {self.object_id}: give a mask or a box")
        if self.box is not None and not isinstance(self.box, Box):
            raise ValueError(f"object {self.object_id}: box: expected a client.Box, got {type(self.box).__name__}")


@dataclass(frozen=True)
class InferenceParams:
    """Per-frame inference settings; zeros and ``None`` take the server's defaults."""

    particles: int = 0
    steps: int = 0
    render_interval: int = 0
    selection: Selection | None = None
    num_hypotheses: int | None = None  # 0 returns every particle
    seed: int | None = None
    max_modes: int = 0  # modes returned per object; 0: the server's default


@dataclass(frozen=True)
class TrackingOptions:
    """Warm-start each object of a stream from its previous pose (zeros: server defaults)."""

    warm_start: bool = True
    start_time: float = 0.0
    steps: int = 0
    lost_score_ratio: float = 0.0
    lost_fit_ratio: float = 0.0


@dataclass(frozen=True)
class Frame:
    """One depth frame and the objects to find in it.

    ``depth (H, W)``: uint16 or float32 (float64 is sent as float32), ``value × depth_scale``
    in ``depth_unit``; 0 marks a pixel without a measurement.
    """

    depth: np.ndarray
    depth_unit: DepthUnit
    intrinsics: Intrinsics
    objects: Sequence[ObjectQuery]
    params: InferenceParams = field(default_factory=InferenceParams)
    depth_scale: float = 1.0
    request_id: str = ""


@dataclass(frozen=True)
class FieldViolation:
    """One bad field of a request, from a ``google.rpc.BadRequest`` detail."""

    field: str
    description: str


@dataclass(frozen=True)
class Hypothesis:
    R: np.ndarray  # (3, 3), object -> camera
    t: np.ndarray  # (3,), metres
    score_norm: float  # norm of the model's final score at the pose
    latent_distance: float  # metres
    rank: int  # 1 is best
    free_space_violation: float | None = None  # fraction of the pose the depth contradicts; None: not checked
    rank_key: float = 0.0  # what the hypotheses were sorted by, smaller first (rank_key_kind, weighed by the check)
    rank_key_kind: RankKeyKind = ""
    denoising_error: float | None = None  # when the score rule ranks by it (the default pipeline)
    fit_residual: float = 0.0  # mean distance of the observed points to the posed surface, capped, metres

    @property
    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous pose."""
        return _homogeneous(self.R, self.t)


def _homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(4, 4)`` from ``R (3, 3)`` and ``t (3,)``."""
    H = np.eye(4)
    H[:3, :3] = R
    H[:3, 3] = t
    return H


@dataclass(frozen=True)
class Axis:
    """A line in the object frame (revision 7): ``direction (3,)`` unit, ``point (3,)`` on it,
    metres."""

    direction: np.ndarray
    point: np.ndarray

    def turn(self, angle_rad: float) -> np.ndarray:
        """``(4, 4)`` the rotation by ``angle_rad`` about this line, right-handed about
        ``direction``: ``x -> R x + (point - R point)``, so the line's points stay in place."""
        u = np.asarray(self.direction, dtype=np.float64)
        u = u / np.linalg.norm(u)  # a server's unit vector, rounded on the wire
        p = np.asarray(self.point, dtype=np.float64)
        K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
        R = np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)  # Rodrigues
        return _homogeneous(R, p - R @ p)


@dataclass(frozen=True)
class Mode:
    """Hypotheses within the server's tolerances of each other (ServerInfo.mode_tolerances), up to
    the object's symmetries: one pose as far as the depth goes."""

    R: np.ndarray  # (3, 3), the pose of the mode's best-ranked hypothesis
    t: np.ndarray  # (3,), metres
    rank: int  # 1 for the first mode, whose pose is the selected one
    rank_key: float  # its pose's Hypothesis.rank_key
    hypothesis_rank: int  # its pose's Hypothesis.rank
    support: int  # particles in the mode
    fit_residual: float  # metres
    free_space_violation: float | None
    # The ranks of the other modes that fit the depth as well within the sensor's noise: only
    # another cue (colour, a grasp that works for all) can choose between them.
    indistinguishable_from: tuple[int, ...] = ()
    # Object frame: every turn of the pose about it fits the depth as well (a can's axis), so the
    # pose is one of a family (:meth:`family`); None: no free axis, or a server before revision 7.
    free_axis: Axis | None = None
    indistinguishable_left_out: int = 0  # modes indistinguishable from this one that max_modes cut off

    @property
    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous pose."""
        return _homogeneous(self.R, self.t)

    def family(self, step_deg: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
        """The poses ``(R (3, 3), t (3,))`` that fit as well as this one: ``H·T`` for ``T`` the
        turn about the free axis every ``step_deg`` degrees from 0 to 360 (this pose first), or
        this pose alone without a free axis."""
        if not step_deg > 0:
            raise ValueError(f"step_deg: expected > 0, got {step_deg!r}")
        if self.free_axis is None:
            return [(self.R, self.t)]
        H = self.matrix
        poses = [H @ self.free_axis.turn(math.radians(a)) for a in np.arange(0.0, 360.0, step_deg)]
        return [(P[:3, :3], P[:3, 3]) for P in poses]


@dataclass(frozen=True)
class ModeTolerances:
    rotation_deg: float  # one mode within this rotation, up to the object's symmetries ...
    translation: float  # ... and this distance between object centres, in diameters
    residual: float  # indistinguishable: fit residuals within this share of the smaller ...
    violation: float  # ... and free-space violations within this much
    # ... and one the other turned by a near-symmetry of the object (ObjectInfo.near_symmetries);
    # False from a server before revision 7.
    near_symmetric_only: bool = False


@dataclass(frozen=True)
class ObjectResult:
    object_id: int
    instance: int
    code: grpc.StatusCode
    message: str
    hypotheses: list[Hypothesis]  # best first
    tracking: TrackingState = ""
    scene_points: int = 0
    violations: list[FieldViolation] = field(default_factory=list)
    object_renders: int = 0  # render-and-encode passes over this object's particles (0 with the latent cache)
    # Share of the scene cloud the server's second look left out before estimating again (0: none)
    second_look_dropped: float = 0.0
    modes: list[Mode] = field(default_factory=list)  # best first; empty from a server before revision 5
    box: Box | None = None  # a box query's box as clipped to the image; None for a mask query
    box_clipped: bool = False  # the box reached outside the image
    # (H, W) bool, the mask the server estimated from (after the box segmentation and the mask
    # cleaning); None unless the query asked for it (return_mask) and the object was answered.
    mask: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.code == grpc.StatusCode.OK

    @property
    def first_set(self) -> list[Mode]:
        """The modes a caller must act on: the first and every returned mode flagged
        indistinguishable from it, in rank order. Empty without modes."""
        if not self.modes:
            return []
        first = self.modes[0]
        return [first, *(m for m in self.modes[1:] if m.rank in first.indistinguishable_from)]

    @property
    def best(self) -> Hypothesis | None:
        """The selected (rank 1) hypothesis, or ``None`` when the object failed."""
        return self.hypotheses[0] if self.hypotheses else None


@dataclass(frozen=True)
class Timing:
    queue_ms: float
    preprocess_ms: float
    inference_ms: float
    total_ms: float
    batch_requests: int
    batch_particles: int
    object_renders: int = 0  # summed over the frame's objects; 0 with the latent cache


@dataclass(frozen=True)
class FrameResult:
    """The answer for one frame. ``code`` is not OK only for a stream frame the server could
    not estimate at all (EstimatePose raises :class:`client.api.PoseServiceError` instead)."""

    request_id: str
    objects: list[ObjectResult]
    timing: Timing
    params: InferenceParams
    code: grpc.StatusCode = grpc.StatusCode.OK
    message: str = ""
    violations: list[FieldViolation] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.code == grpc.StatusCode.OK


@dataclass(frozen=True)
class NearSymmetries:
    """The turns of an object's shape that move its surface by at most ``tolerance`` metres on
    average (revision 7): ``turns (S, 4, 4)`` transforms ``T`` of the object frame, metres, such that
    pose ``H`` and ``H·T`` cast the same depth within the sensor's noise; ``displacement`` each
    turn's mean surface displacement, metres; ``free_axis`` a line every turn about which moves the
    surface by at most ``free_axis_displacement`` metres, both None without one."""

    turns: np.ndarray
    displacement: tuple[float, ...]
    free_axis: Axis | None
    free_axis_displacement: float | None
    tolerance: float


@dataclass(frozen=True)
class ObjectInfo:
    object_id: int
    name: str
    diameter: float  # metres
    symmetric: bool
    bbox_min: np.ndarray  # (3,) metres, object frame
    bbox_size: np.ndarray  # (3,) metres
    cloud_points: int
    near_symmetries: NearSymmetries | None = None  # None from a server before revision 7


@dataclass(frozen=True)
class ServerLimits:
    max_particles: int
    max_steps: int
    max_objects_per_request: int
    max_batch_particles: int
    max_queue_delay_ms: float
    max_queue_size: int
    max_receive_message_bytes: int
    max_send_message_bytes: int
    min_scene_points: int
    frame_budget_ms: float = 0.0  # 0: no time budget, or a server before revision 8


@dataclass(frozen=True)
class ServerInfo:
    server_version: str
    model_name: str
    model_version: str
    model_config: dict
    model_metadata: dict[str, str]
    device: str
    objects: list[ObjectInfo]
    limits: ServerLimits
    defaults: InferenceParams
    tracking_defaults: TrackingOptions
    protocol_revision: int = 0  # 0: a server from before revision 2 (score_norm held the ranking key)
    preset: str = ""
    mode_tolerances: ModeTolerances | None = None  # None from a server before revision 5
