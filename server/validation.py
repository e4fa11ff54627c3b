"""Request checks and decoding: protocol messages in, engine inputs out, every refusal with a
message that names the field.

Frame-level problems raise :class:`RequestError` (the call, or the stream frame, fails).
Problems of one object are kept on that object (:attr:`PreparedObject.error`), so the frame's
other objects are still estimated.

An object comes as a mask or as a 2D box. The frame's masks are decoded first; its boxes are then
segmented together by depth (:mod:`model.inference.boxes`), around the pixels the masks give to
other objects, and each mask, sent or segmented, goes on to the same cleaning and back-projection.
"""
from __future__ import annotations

import io
import itertools
import logging
import math
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field

import grpc
import numpy as np
from google.protobuf import any_pb2, duration_pb2
from google.rpc import error_details_pb2, status_pb2
from PIL import Image, UnidentifiedImageError

from client.convert import SELECTIONS
from client.stubs import pose_estimator_pb2 as pb
from model.inference.boxes import Box, BoxSegment, segment_boxes_in_detail
from model.inference.clean import CleanConfig, EmptyAfterCleaning, clean_mask
from model.data.pointcloud import CameraIntrinsics, backproject
from model.inference.types import BoxRegion, InferenceParams
from model.inference.verify import DepthView

from server.logs import event
from server.objects import ServedObject

log = logging.getLogger(__name__)
_SELECTION_NAMES = {value: name for name, value in SELECTIONS.items()}
_METRES_PER_UNIT = {pb.DEPTH_UNIT_METRE: 1.0, pb.DEPTH_UNIT_MILLIMETRE: 1e-3}
_DEPTH_DTYPES = {pb.DEPTH_ENCODING_UINT16: np.dtype("<u2"), pb.DEPTH_ENCODING_FLOAT32: np.dtype("<f4")}
_MASK_MODES = ("1", "L", "I", "I;16", "I;16B", "I;16L")
# Beyond these a request is a mistake (or an attack), and its back-projected points would reach
# magnitudes where the model's float32 arithmetic overflows.
MAX_IMAGE_SIDE = 16384
FOCAL_RANGE_PX = (1.0, 1e6)
MAX_DEPTH_M = 1000.0
# Two boxes of a frame this alike hold one object: segmented together, they would split its
# pixels between two estimates, so the later one is refused.
SAME_BOX_IOU = 0.95
_FRAME_KEYS = itertools.count()  # tells one frame's box queries from another's in a shared batch


class RequestError(Exception):
    """A refusal: a gRPC code, a message, the bad fields and, for overload, a retry delay."""

    def __init__(self, code: grpc.StatusCode, message: str,
                 violations: list[tuple[str, str]] | None = None, retry_delay_s: float | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.violations = violations or []
        self.retry_delay_s = retry_delay_s

    @classmethod
    def invalid(cls, violations: list[tuple[str, str]]) -> "RequestError":
        return cls(grpc.StatusCode.INVALID_ARGUMENT, "; ".join(f"{f}: {d}" for f, d in violations), violations)

    def to_status(self) -> status_pb2.Status:
        """As a ``google.rpc.Status`` with BadRequest / RetryInfo details."""
        status = status_pb2.Status(code=self.code.value[0], message=self.message)
        if self.violations:
            bad = error_details_pb2.BadRequest(field_violations=[
                error_details_pb2.BadRequest.FieldViolation(field=f, description=d) for f, d in self.violations
            ])
            status.details.append(_pack(bad))
        if self.retry_delay_s is not None:
            delay = duration_pb2.Duration()
            delay.FromNanoseconds(int(self.retry_delay_s * 1e9))
            status.details.append(_pack(error_details_pb2.RetryInfo(retry_delay=delay)))
        return status


def _pack(message) -> any_pb2.Any:
    packed = any_pb2.Any()
    packed.Pack(message)
    return packed


@dataclass
class FrameBudget:
    """The most inference time a frame may ask for, ``budget_ms``, against this server's measured
    cost of one particle through one Langevin step with everything after it (ICP, the ranking),
    ``ms_per_particle_step``: None until the warm-up has measured it, and nothing is refused."""

    budget_ms: float
    default_particle_steps: int  # the server's default particles × steps
    ms_per_particle_step: float | None = None

    def check(self, params: InferenceParams, objects: int) -> None:
        """Raises RequestError (RESOURCE_EXHAUSTED) naming the setting and the budget for a frame
        of ``objects`` whose ``params`` would take longer. A frame within the server's defaults
        is never refused, however slow the machine: it is what the server is there to answer."""
        if self.ms_per_particle_step is None or params.particles * params.steps <= self.default_particle_steps:
            return
        expected_ms = objects * params.particles * params.steps * self.ms_per_particle_step
        if expected_ms <= self.budget_ms:
            return
        field = "params.steps" if params.steps >= params.particles else "params.particles"
        raise RequestError(
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            f"{field}: {objects} object(s) × {params.particles} particles × {params.steps} steps would take about "
            f"{expected_ms / 1e3:.1f} s here ({self.ms_per_particle_step:.3f} ms a particle-step, measured at start-up), "
            f"beyond this server's budget of {self.budget_ms / 1e3:g} s for one frame (frame_budget_ms): ask for "
            f"fewer particles or steps, or fewer objects a frame",
            [(field, f"the frame would take about {expected_ms:.0f} ms; the budget is {self.budget_ms:.0f} ms")],
        )


@dataclass(frozen=True)
class Limits:
    max_particles: int
    max_steps: int
    max_objects_per_request: int
    max_batch_particles: int
    min_scene_points: int
    clean: CleanConfig | None = None  # the mask cleaning (model.inference.clean); None passes masks through
    budget: FrameBudget | None = None  # None: no time budget


@dataclass(frozen=True)
class Defaults:
    particles: int
    steps: int
    render_interval: int
    selection: str
    num_hypotheses: int
    max_modes: int  # modes a response keeps of each object; 0: every mode
    latent_cache: bool = False  # the estimator looks object latents up: k does not apply


@dataclass(frozen=True)
class TrackingDefaults:
    """The server's tracking settings, for the options a stream leaves at 0."""

    start_time: float
    lost_score_ratio: float
    lost_fit_ratio: float
    # A warm start begins near the answer: a few particles cover where the object can have moved.
    particles: int = 5
    scene_sample: int | None = None  # points of the scene cloud a warm start draws; None: the model's own


@dataclass(frozen=True)
class TrackingSettings:
    warm_start: bool
    start_time: float
    steps: int
    lost_score_ratio: float
    lost_fit_ratio: float


@dataclass
class PreparedObject:
    object_id: int
    instance: int
    served: ServedObject | None = None
    scene_points: np.ndarray | None = None  # (P, 3) metres, camera frame
    error: RequestError | None = None
    valid_pixels: int = 0
    # (H, W) bool: the pixels back-projected, after the box segmentation and the mask cleaning.
    mask: np.ndarray | None = None
    box: Box | None = None  # a box query's box, clipped to the image
    box_clipped: bool = False  # the box reached outside the image
    return_mask: bool = False  # the response carries ``mask``
    region: BoxRegion | None = None  # a box query's candidate points, for the second look

    @property
    def key(self) -> tuple[int, int]:
        return self.object_id, self.instance


@dataclass
class PreparedFrame:
    request_id: str
    params: InferenceParams
    max_modes: int  # modes the response keeps of each object (0: every mode); the estimator returns them all
    view: DepthView  # the decoded depth image and camera: the ranking's depth check, a track's camera
    objects: list[PreparedObject] = field(default_factory=list)


def resolve_params(msg: pb.InferenceParams, defaults: Defaults, limits: Limits) -> tuple[InferenceParams, int]:
    """The engine's parameters (defaults filled in, limits checked, a seed drawn if unset) and the
    modes the response keeps of each object (``max_modes``, 0: every mode)."""
    particles = msg.particles or defaults.particles
    steps = msg.steps or defaults.steps
    k = msg.render_interval or defaults.render_interval
    hypotheses = msg.num_hypotheses if msg.HasField("num_hypotheses") else defaults.num_hypotheses
    problems = []
    if particles > limits.max_particles:
        problems.append(("params.particles", f"{particles} exceeds this server's limit of {limits.max_particles}"))
    if steps > limits.max_steps:
        problems.append(("params.steps", f"{steps} exceeds this server's limit of {limits.max_steps}"))
    if k > steps:
        problems.append(("params.render_interval", f"{k} exceeds steps {steps}"))
    if msg.selection not in _SELECTION_NAMES and msg.selection != pb.SELECTION_RULE_UNSPECIFIED:
        problems.append(("params.selection", f"unknown rule {msg.selection}"))
    if hypotheses > particles:
        problems.append(("params.num_hypotheses", f"{hypotheses} exceeds particles {particles}"))
    if msg.max_modes < 0:
        problems.append(("params.max_modes", f"{msg.max_modes} is negative: ask for 0 (the server's default) or more"))
    if problems:
        raise RequestError.invalid(problems)
    selection = _SELECTION_NAMES.get(msg.selection, defaults.selection)
    seed = msg.seed if msg.HasField("seed") else secrets.randbits(63)
    params = InferenceParams(particles=particles, steps=steps, render_interval=k, selection=selection,
                             num_hypotheses=hypotheses, seed=seed)
    return params, msg.max_modes or defaults.max_modes


def echoed_render_interval(k: int, latent_cache: bool) -> int:
    """The k a response (or GetServerInfo.defaults) reports: 0 when the latent cache supplies the
    object latents, so that nothing is rendered and k does not apply."""
    return 0 if latent_cache else k


def params_to_proto(params: InferenceParams, max_modes: int, latent_cache: bool) -> pb.InferenceParams:
    """The parameters a frame ran with and the modes it kept, as its response echoes them (see
    :func:`echoed_render_interval`)."""
    return pb.InferenceParams(particles=params.particles, steps=params.steps,
                              render_interval=echoed_render_interval(params.render_interval, latent_cache),
                              selection=SELECTIONS[params.selection], num_hypotheses=params.num_hypotheses, seed=params.seed,
                              max_modes=max_modes)


def resolve_tracking(msg: pb.TrackingOptions, params: InferenceParams, defaults: TrackingDefaults,
                     limits: Limits) -> TrackingSettings:
    """Tracking options with the server's ``defaults`` filled in where a field is 0 (its
    ``start_time`` and both lost ratios; the steps follow the frame's own)."""
    t0 = msg.start_time or defaults.start_time
    problems = []
    if not (math.isfinite(t0) and 0.0 < t0 <= 1.0):
        problems.append(("tracking.start_time", f"must be in (0, 1], got {t0}"))
        t0 = defaults.start_time
    steps = msg.steps or max(1, math.ceil(t0 * params.steps))
    if steps > limits.max_steps:
        problems.append(("tracking.steps", f"{steps} exceeds this server's limit of {limits.max_steps}"))
    ratios = {}
    for name in ("lost_score_ratio", "lost_fit_ratio"):
        ratios[name] = getattr(msg, name) or getattr(defaults, name)
        if not ratios[name] > 0:  # NaN fails too; inf: that rule never calls a track lost
            problems.append((f"tracking.{name}", f"must be > 0 (inf: never lost), got {ratios[name]}"))
    if problems:
        raise RequestError.invalid(problems)
    return TrackingSettings(msg.warm_start, t0, steps, **ratios)


def decode_intrinsics(msg: pb.CameraIntrinsics) -> CameraIntrinsics:
    problems = []
    low, high = FOCAL_RANGE_PX
    for name in ("fx", "fy"):
        value = getattr(msg, name)
        if not (math.isfinite(value) and low <= value <= high):
            problems.append((f"intrinsics.{name}",
                             f"must be a finite number of pixels in [{low:g}, {high:g}], got {value}"))
    for name in ("width", "height"):
        value = getattr(msg, name)
        if not 1 <= value <= MAX_IMAGE_SIDE:
            # uint32 on the wire: a client that sends -n gets 2³² − n here.
            wrapped = f" (that is {value - 2**32} sent as uint32)" if value >= 2**31 else ""
            problems.append((f"intrinsics.{name}", f"must be in [1, {MAX_IMAGE_SIDE}] pixels, got {value}{wrapped}"))
    for name, side in (("cx", "width"), ("cy", "height")):
        value, size = getattr(msg, name), getattr(msg, side)
        if not math.isfinite(value):
            problems.append((f"intrinsics.{name}", f"must be finite, got {value}"))
        # Against a bad size, that size's own error is the one to report.
        elif 1 <= size <= MAX_IMAGE_SIDE and not 0.0 <= value <= size:
            problems.append((f"intrinsics.{name}", f"must lie in the image, in [0, {side} = {size}], got {value}"))
    if problems:
        raise RequestError.invalid(problems)
    return CameraIntrinsics(msg.fx, msg.fy, msg.cx, msg.cy, msg.width, msg.height)


def decode_depth(msg: pb.DepthImage, intrinsics: CameraIntrinsics) -> np.ndarray:
    """``(H, W)`` float32 metres, 0 where there is no measurement."""
    problems = []
    dtype = _DEPTH_DTYPES.get(msg.encoding)
    if dtype is None:
        problems.append(("depth.encoding", "must be DEPTH_ENCODING_UINT16 or DEPTH_ENCODING_FLOAT32"))
    if msg.unit not in _METRES_PER_UNIT:
        problems.append(("depth.unit", "must be DEPTH_UNIT_METRE or DEPTH_UNIT_MILLIMETRE (no default: "
                                       "a wrong unit silently scales every pose)"))
    scale = msg.scale or 1.0
    if not (math.isfinite(scale) and scale > 0):
        problems.append(("depth.scale", f"must be a finite number > 0 (or 0 for 1), got {msg.scale}"))
    if dtype is not None:
        expected = intrinsics.width * intrinsics.height * dtype.itemsize
        if len(msg.data) != expected:
            problems.append(("depth.data", f"{len(msg.data)} bytes; expected width × height × {dtype.itemsize} = "
                                           f"{intrinsics.width} × {intrinsics.height} × {dtype.itemsize} = {expected}"))
    if problems:
        raise RequestError.invalid(problems)
    values = np.frombuffer(msg.data, dtype=dtype).reshape(intrinsics.height, intrinsics.width)
    if dtype.kind == "f":
        bad = int(np.count_nonzero(~(values >= 0) | ~np.isfinite(values)))  # NaN fails both tests
        if bad:
            raise RequestError.invalid([("depth.data", f"{bad} values are negative, NaN or infinite; "
                                                       "send 0 for pixels without a measurement")])
    # In float64: a huge scale must show up as a far depth here, not overflow to inf (or 0 × inf = NaN).
    metres = values.astype(np.float64) * (scale * _METRES_PER_UNIT[msg.unit])
    far = int(np.count_nonzero(~(metres <= MAX_DEPTH_M)))
    if far:
        raise RequestError.invalid([("depth.data", f"{far} values are beyond {MAX_DEPTH_M:g} m once scaled "
                                                   f"(× scale {scale:g} in {pb.DepthUnit.Name(msg.unit)}); "
                                                   "check depth.scale and depth.unit")])
    return metres.astype(np.float32)


def decode_mask(msg: pb.Mask, intrinsics: CameraIntrinsics, where: str) -> np.ndarray:
    """``(H, W)`` bool. Raises RequestError (INVALID_ARGUMENT) naming ``where``."""
    shape = (intrinsics.height, intrinsics.width)
    kind = msg.WhichOneof("encoding")
    if kind == "raw":
        if len(msg.raw) != shape[0] * shape[1]:
            raise RequestError.invalid([(f"{where}.raw", f"{len(msg.raw)} bytes; expected width × height = "
                                                         f"{shape[1]} × {shape[0]} = {shape[0] * shape[1]}")])
        return np.frombuffer(msg.raw, dtype=np.uint8).reshape(shape) != 0
    if kind == "png":
        try:
            image = Image.open(io.BytesIO(msg.png), formats=["PNG"])
            # The header gives the size: check it before decoding, so a huge image costs nothing.
            if image.size != (shape[1], shape[0]):
                raise RequestError.invalid([(f"{where}.png", f"image is {image.size[0]} × {image.size[1]}; "
                                                             f"expected {shape[1]} × {shape[0]}")])
            if image.mode not in _MASK_MODES:
                raise RequestError.invalid([(f"{where}.png", f"expected a single-channel image, got mode {image.mode}")])
            return np.asarray(image) != 0
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
            raise RequestError.invalid([(f"{where}.png", f"not a readable PNG ({e})")]) from None
    raise RequestError.invalid([(where, "no mask: set raw or png")])


def decode_box(msg: pb.Box, intrinsics: CameraIntrinsics, where: str) -> tuple[Box, bool]:
    """The box clipped to the image, and whether it reached outside. Raises RequestError
    (INVALID_ARGUMENT) naming ``where`` for a width or height ≤ 0 or a box wholly outside."""
    problems = [(f"{where}.{name}", f"must be > 0, got {getattr(msg, name)}")
                for name in ("width", "height") if getattr(msg, name) <= 0]
    if problems:
        raise RequestError.invalid(problems)
    box = Box(msg.x, msg.y, msg.width, msg.height)
    clipped = box.clipped(intrinsics.width, intrinsics.height)
    if clipped is None:
        raise RequestError.invalid([(where, f"x {box.x}, y {box.y}, width {box.width}, height {box.height} lies "
                                            f"wholly outside the {intrinsics.width} × {intrinsics.height} image")])
    return clipped, clipped != box


def prepare_frame(request: pb.EstimatePoseRequest, objects: Mapping[int, ServedObject],
                  defaults: Defaults, limits: Limits) -> PreparedFrame:
    """Check and decode a frame. Raises RequestError for the frame; object problems stay on
    their :class:`PreparedObject`."""
    queries = request.objects
    problems = []
    if not queries:
        problems.append(("objects", "no object query: ask for at least one object"))
    if len(queries) > limits.max_objects_per_request:
        problems.append(("objects", f"{len(queries)} queries exceed this server's limit of "
                                    f"{limits.max_objects_per_request}"))
    seen: dict[tuple[int, int], int] = {}
    for i, q in enumerate(queries):
        key = (q.object_id, q.instance)
        if key in seen:
            problems.append((f"objects[{i}]", f"repeats (object_id {q.object_id}, instance {q.instance}) of "
                                              f"objects[{seen[key]}]; set instance to tell them apart"))
        seen.setdefault(key, i)
    if problems:
        raise RequestError.invalid(problems)
    params, max_modes = resolve_params(request.params, defaults, limits)
    total = params.particles * len(queries)
    if total > limits.max_batch_particles:
        raise RequestError.invalid([("params.particles", f"{len(queries)} objects × {params.particles} particles = "
                                                         f"{total} exceed one batch ({limits.max_batch_particles})")])
    if limits.budget is not None:
        limits.budget.check(params, len(queries))  # before the depth is decoded: a refusal costs nothing
    intrinsics = decode_intrinsics(request.intrinsics)
    depth = decode_depth(request.depth, intrinsics)
    return PreparedFrame(request.request_id, params, max_modes, DepthView(depth, intrinsics),
                         _prepare_objects(request, objects, depth, intrinsics, limits))


def _prepare_objects(request: pb.EstimatePoseRequest, objects: Mapping[int, ServedObject], depth: np.ndarray,
                     intrinsics: CameraIntrinsics, limits: Limits) -> list[PreparedObject]:
    """One :class:`PreparedObject` per query, in query order: the masks decoded, the boxes
    segmented in one pass around the pixels the masks claim, then every mask cleaned and
    back-projected."""
    prepared, masks, boxes = [], {}, {}
    for i, q in enumerate(request.objects):
        obj = PreparedObject(q.object_id, q.instance, served=objects.get(q.object_id), return_mask=q.return_mask)
        prepared.append(obj)
        where = f"objects[{i}]"
        try:
            if obj.served is None:
                known = ", ".join(str(k) for k in sorted(objects))
                raise RequestError(grpc.StatusCode.NOT_FOUND,
                                   f"{where}.object_id: no object {q.object_id} on this server (known: {known})",
                                   [(f"{where}.object_id", f"unknown object {q.object_id}")])
            region = q.WhichOneof("region")
            if region == "mask":
                mask = decode_mask(q.mask, intrinsics, f"{where}.mask")
                if not mask.any():
                    raise RequestError.invalid([(f"{where}.mask", "no pixel is set")])
                masks[i] = mask
            elif region == "box":
                obj.box, obj.box_clipped = decode_box(q.box, intrinsics, f"{where}.box")
                if obj.box_clipped:
                    event(log, logging.INFO, "box clipped", request_id=request.request_id, field=f"{where}.box",
                          box=[q.box.x, q.box.y, q.box.width, q.box.height],
                          clipped=[obj.box.x, obj.box.y, obj.box.width, obj.box.height])
                boxes[i] = obj.box
            else:
                raise RequestError.invalid([(where, "set mask or box")])
        except RequestError as e:
            obj.error = e
    for j, i, iou in _repeated_boxes(boxes):
        prepared[j].error = RequestError(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"objects[{j}].box: covers the same pixels as objects[{i}].box (IoU {iou:.2f}); one box holds one "
            f"object: send each object's own box, or a mask",
            [(f"objects[{j}].box", f"covers the same pixels as objects[{i}].box (IoU {iou:.2f})")],
        )
        del boxes[j]
    sources = {i: f"objects[{i}].mask" for i in masks}
    segments = _segment_boxes(boxes, prepared, list(masks.values()), depth, intrinsics)
    for i, segment in segments.items():
        masks[i], sources[i] = segment.mask, f"objects[{i}].box"
    frame = next(_FRAME_KEYS)
    for i in sorted(masks):
        _back_project(prepared[i], sources[i], masks[i], depth, intrinsics, limits)
        if i in segments and prepared[i].error is None:
            # Every point the box may hold, for the second look to share out among the frame's
            # boxes once their first estimates say whose each surface is.
            prepared[i].region = BoxRegion.of(depth, segments[i].candidates, prepared[i].mask, intrinsics, frame)
    return prepared


def _segment_boxes(boxes: Mapping[int, Box], prepared: list[PreparedObject], claimed: list[np.ndarray],
                   depth: np.ndarray, intrinsics: CameraIntrinsics) -> dict[int, BoxSegment]:
    """The segment of each box query ``i`` (``boxes[i]``, clipped) whose segmentation kept a
    pixel, all segmented in one call, so that overlapping boxes share their pixels out, and around
    the pixels of the frame's masks, ``claimed`` (each ``(H, W)`` bool); a box that kept none fails
    its object."""
    if not boxes:
        return {}
    order = sorted(boxes)
    segments = segment_boxes_in_detail(depth, intrinsics, [boxes[i] for i in order],
                                       [prepared[i].served.model.diameter for i in order],
                                       np.logical_or.reduce(claimed) if claimed else None)
    kept = {}
    for i, segment in zip(order, segments):
        if segment.mask.any():
            kept[i] = segment
            continue
        where = f"objects[{i}].box"
        dropped = ", ".join(f"{step} {int(n)}" for step, n in segment.dropped.items())
        found = (f"kept none of its {segment.valid} pixels with valid depth (dropped per step: {dropped})"
                 if segment.valid else "found no pixel with valid depth in it")
        prepared[i].error = RequestError(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"{where}: the box segmentation {found}; send a box around the object, or a mask",
            [(where, f"no pixel kept ({segment.valid} with valid depth in the box)")],
        )
    return kept


def _repeated_boxes(boxes: Mapping[int, Box]) -> list[tuple[int, int, float]]:
    """``(j, i, IoU)`` for each box ``j`` (query order) that covers the same pixels as an earlier
    box ``i`` that is not itself a repeat: IoU ≥ SAME_BOX_IOU."""
    kept: list[int] = []
    repeats = []
    for j in sorted(boxes):
        ious = [(i, boxes[i].iou(boxes[j])) for i in kept]
        same = [(i, iou) for i, iou in ious if iou >= SAME_BOX_IOU]
        if same:
            repeats.append((j, *same[0]))
        else:
            kept.append(j)
    return repeats


def _back_project(obj: PreparedObject, where: str, mask: np.ndarray, depth: np.ndarray,
                  intrinsics: CameraIntrinsics, limits: Limits) -> None:
    """Clean ``mask (H, W)`` (a query's own, or what the box segmentation kept of ``obj.box``) and
    back-project it: ``obj``'s scene points and mask, or its error naming ``where``."""
    masked = int(np.count_nonzero(mask))
    if limits.clean is not None:
        cleaned = clean_mask(depth, mask, intrinsics, obj.served.model.diameter, limits.clean)
        if cleaned.emptied_by is not None:
            advice = "a box around the object, or a mask" if obj.box is not None else \
                "a mask on the object's own surface"
            obj.error = RequestError(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"{where}: {EmptyAfterCleaning(cleaned)}; send {advice}, or serve with --no-clean-masks",
                [(where, f"emptied by the cleaning rule '{cleaned.emptied_by}'")],
            )
            return
        mask = cleaned.mask
    points = backproject(depth, mask, intrinsics)
    obj.valid_pixels = len(points)
    if len(points) < limits.min_scene_points:
        if obj.box is not None:
            in_box = int(np.count_nonzero(depth[obj.box.slices] > 0))
            counts = f"{len(points)} of the {in_box} pixels with valid depth in the box are kept as the object's"
            short = f"{len(points)} valid depth pixels kept of the box"
        else:
            counts = f"{len(points)} of the {masked} masked pixels have valid depth"
            short = f"{len(points)} valid depth pixels under the mask"
        obj.error = RequestError(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"{where}: {counts}; at least {limits.min_scene_points} are needed",
            [(where, short)],
        )
        return
    obj.scene_points = points
    obj.mask = mask

