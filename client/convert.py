"""Between the client's typed values (:mod:`client.types`) and the protocol's messages.

The server uses the pose and enum conversions too, so both ends agree on them by construction.
"""
from __future__ import annotations

import io
import json
from typing import Literal

import grpc
import numpy as np
from google.rpc import error_details_pb2, status_pb2
from PIL import Image

from client.stubs import pose_estimator_pb2 as pb
from client.types import (
    Axis,
    Box,
    FieldViolation,
    Frame,
    FrameResult,
    Hypothesis,
    InferenceParams,
    Mode,
    ModeTolerances,
    NearSymmetries,
    ObjectInfo,
    ObjectQuery,
    ObjectResult,
    ServerInfo,
    ServerLimits,
    Timing,
    TrackingOptions,
)

MaskEncoding = Literal["png", "raw"]

# The protocol revision this package speaks (ServerInfo.protocol_revision; the .proto's notes).
PROTOCOL_REVISION = 8
SELECTIONS: dict[str, int] = {"score": pb.SELECTION_RULE_SCORE, "latent": pb.SELECTION_RULE_LATENT,
                              "joint": pb.SELECTION_RULE_JOINT}
RANK_KEY_KINDS: dict[str, int] = {
    "denoising_error": pb.RANK_KEY_KIND_DENOISING_ERROR, "score_norm": pb.RANK_KEY_KIND_SCORE_NORM,
    "noise_norm": pb.RANK_KEY_KIND_NOISE_NORM, "latent_distance": pb.RANK_KEY_KIND_LATENT_DISTANCE,
    "joint": pb.RANK_KEY_KIND_JOINT,
}
_RANK_KEY_NAMES = {v: k for k, v in RANK_KEY_KINDS.items()}
DEPTH_UNITS: dict[str, int] = {"m": pb.DEPTH_UNIT_METRE, "mm": pb.DEPTH_UNIT_MILLIMETRE}
TRACKING_STATES: dict[int, str] = {
    pb.TRACKING_STATE_UNSPECIFIED: "",
    pb.TRACKING_STATE_INITIALISED: "initialised",
    pb.TRACKING_STATE_TRACKED: "tracked",
    pb.TRACKING_STATE_RECOVERED: "recovered",
    pb.TRACKING_STATE_RESET: "reset",
}
_STATUS_CODES = {code.value[0]: code for code in grpc.StatusCode}


def status_code(value: int) -> grpc.StatusCode:
    """The :class:`grpc.StatusCode` of a ``google.rpc.Code`` number."""
    return _STATUS_CODES.get(value, grpc.StatusCode.UNKNOWN)


def violations_from_status(status: status_pb2.Status) -> list[FieldViolation]:
    """The field violations of every ``google.rpc.BadRequest`` among a status's details."""
    found = []
    for detail in status.details:
        if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad = error_details_pb2.BadRequest()
            detail.Unpack(bad)
            found.extend(FieldViolation(v.field, v.description) for v in bad.field_violations)
    return found


# -- poses and parameters ---------------------------------------------------------------------
def pose_to_proto(R: np.ndarray, t: np.ndarray) -> pb.Pose:
    return pb.Pose(rotation=np.asarray(R, dtype=np.float64).reshape(9).tolist(),
                   translation=np.asarray(t, dtype=np.float64).reshape(3).tolist())


def pose_from_proto(pose: pb.Pose) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3, 3), t (3,))``; raises ValueError unless there are 9 and 3 numbers."""
    if len(pose.rotation) != 9 or len(pose.translation) != 3:
        raise ValueError(f"pose: expected 9 rotation and 3 translation numbers, "
                         f"got {len(pose.rotation)} and {len(pose.translation)}")
    return np.array(pose.rotation, dtype=np.float64).reshape(3, 3), np.array(pose.translation, dtype=np.float64)


def axis_to_proto(axis) -> pb.Axis | None:
    """An axis (anything with ``direction`` and ``point``, (3,) each: the client's :class:`Axis`
    or the server's free axis) as a message; None for None."""
    if axis is None:
        return None
    return pb.Axis(direction=np.asarray(axis.direction, dtype=np.float64).tolist(),
                   point=np.asarray(axis.point, dtype=np.float64).tolist())


def axis_from_proto(axis: pb.Axis) -> Axis:
    """Raises ValueError unless direction and point hold 3 numbers each."""
    if len(axis.direction) != 3 or len(axis.point) != 3:
        raise ValueError(f"axis: expected 3 direction and 3 point numbers, "
                         f"got {len(axis.direction)} and {len(axis.point)}")
    return Axis(np.array(axis.direction, dtype=np.float64), np.array(axis.point, dtype=np.float64))


def _transform_from_proto(pose: pb.Pose) -> np.ndarray:
    """``(4, 4)`` from a Pose message."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = pose_from_proto(pose)
    return T


def params_to_proto(params: InferenceParams) -> pb.InferenceParams:
    msg = pb.InferenceParams(particles=params.particles, steps=params.steps, render_interval=params.render_interval)
    if params.selection is not None:
        if params.selection not in SELECTIONS:
            raise ValueError(f"selection: expected one of {sorted(SELECTIONS)}, got {params.selection!r}")
        msg.selection = SELECTIONS[params.selection]
    if params.num_hypotheses is not None:
        msg.num_hypotheses = params.num_hypotheses
    if params.seed is not None:
        msg.seed = params.seed
    msg.max_modes = params.max_modes
    return msg


def params_from_proto(msg: pb.InferenceParams) -> InferenceParams:
    selection = {v: k for k, v in SELECTIONS.items()}.get(msg.selection)
    return InferenceParams(
        particles=msg.particles,
        steps=msg.steps,
        render_interval=msg.render_interval,
        selection=selection,  # type: ignore[arg-type]
        num_hypotheses=msg.num_hypotheses if msg.HasField("num_hypotheses") else None,
        seed=msg.seed if msg.HasField("seed") else None,
        max_modes=msg.max_modes,
    )


def tracking_to_proto(options: TrackingOptions) -> pb.TrackingOptions:
    return pb.TrackingOptions(warm_start=options.warm_start, start_time=options.start_time,
                              steps=options.steps, lost_score_ratio=options.lost_score_ratio,
                              lost_fit_ratio=options.lost_fit_ratio)


def tracking_from_proto(msg: pb.TrackingOptions) -> TrackingOptions:
    return TrackingOptions(warm_start=msg.warm_start, start_time=msg.start_time,
                           steps=msg.steps, lost_score_ratio=msg.lost_score_ratio, lost_fit_ratio=msg.lost_fit_ratio)


# -- requests ---------------------------------------------------------------------------------
def encode_mask(mask: np.ndarray, encoding: MaskEncoding = "png") -> pb.Mask:
    """A ``(H, W)`` mask, non-zero = object, as PNG (small on the wire) or raw bytes."""
    binary = (np.asarray(mask) != 0).astype(np.uint8)
    if binary.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {binary.shape}")
    if encoding == "raw":
        return pb.Mask(raw=binary.tobytes())
    buffer = io.BytesIO()
    Image.fromarray(binary * 255, mode="L").save(buffer, format="PNG")
    return pb.Mask(png=buffer.getvalue())


def decode_mask_png(data: bytes) -> np.ndarray:
    """``(H, W)`` bool, non-zero = object, from a single-channel PNG."""
    with Image.open(io.BytesIO(data), formats=["PNG"]) as image:
        return np.asarray(image) != 0


def box_to_proto(box) -> pb.Box:
    """A box (anything with ``x``, ``y``, ``width`` and ``height`` in pixels: the client's
    :class:`Box` or the server's) as a message."""
    return pb.Box(x=int(box.x), y=int(box.y), width=int(box.width), height=int(box.height))


def box_from_proto(msg: pb.Box) -> Box:
    return Box(msg.x, msg.y, msg.width, msg.height)


def query_to_proto(query: ObjectQuery, mask_encoding: MaskEncoding = "png") -> pb.ObjectQuery:
    msg = pb.ObjectQuery(object_id=query.object_id, instance=query.instance, return_mask=query.return_mask)
    if query.box is not None:
        msg.box.CopyFrom(box_to_proto(query.box))
    else:
        msg.mask.CopyFrom(encode_mask(query.mask, mask_encoding))
    return msg


def depth_to_proto(depth: np.ndarray, unit: str, scale: float = 1.0) -> pb.DepthImage:
    depth = np.asarray(depth)
    if unit not in DEPTH_UNITS:
        raise ValueError(f"depth unit: expected one of {sorted(DEPTH_UNITS)}, got {unit!r}")
    if depth.dtype == np.uint16:
        encoding, data = pb.DEPTH_ENCODING_UINT16, depth.astype("<u2").tobytes()
    elif np.issubdtype(depth.dtype, np.floating):
        encoding, data = pb.DEPTH_ENCODING_FLOAT32, depth.astype("<f4").tobytes()
    else:
        raise ValueError(f"depth: expected uint16 or float values, got {depth.dtype}")
    return pb.DepthImage(encoding=encoding, unit=DEPTH_UNITS[unit], scale=scale, data=data)


def frame_to_proto(frame: Frame, mask_encoding: MaskEncoding = "png") -> pb.EstimatePoseRequest:
    k = frame.intrinsics
    return pb.EstimatePoseRequest(
        request_id=frame.request_id,
        depth=depth_to_proto(frame.depth, frame.depth_unit, frame.depth_scale),
        intrinsics=pb.CameraIntrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height),
        objects=[query_to_proto(q, mask_encoding) for q in frame.objects],
        params=params_to_proto(frame.params),
    )


# -- responses --------------------------------------------------------------------------------
def _hypothesis(msg: pb.Hypothesis) -> Hypothesis:
    R, t = pose_from_proto(msg.pose)
    return Hypothesis(R=R, t=t, score_norm=msg.score_norm, latent_distance=msg.latent_distance, rank=msg.rank,
                      free_space_violation=msg.free_space_violation if msg.HasField("free_space_violation") else None,
                      rank_key=msg.rank_key, rank_key_kind=_RANK_KEY_NAMES.get(msg.rank_key_kind, ""),  # type: ignore[arg-type]
                      denoising_error=msg.denoising_error if msg.HasField("denoising_error") else None,
                      fit_residual=msg.fit_residual)


def _mode(msg: pb.Mode) -> Mode:
    R, t = pose_from_proto(msg.pose)
    return Mode(R=R, t=t, rank=msg.rank, rank_key=msg.rank_key, hypothesis_rank=msg.hypothesis_rank,
                support=msg.support, fit_residual=msg.fit_residual,
                free_space_violation=msg.free_space_violation if msg.HasField("free_space_violation") else None,
                indistinguishable_from=tuple(msg.indistinguishable_from),
                free_axis=axis_from_proto(msg.free_axis) if msg.HasField("free_axis") else None,
                indistinguishable_left_out=msg.indistinguishable_left_out)


def object_result_from_proto(msg: pb.ObjectResult) -> ObjectResult:
    return ObjectResult(
        object_id=msg.object_id,
        instance=msg.instance,
        code=status_code(msg.status.code),
        message=msg.status.message,
        hypotheses=[_hypothesis(h) for h in msg.hypotheses],
        tracking=TRACKING_STATES.get(msg.tracking, ""),  # type: ignore[arg-type]
        scene_points=msg.scene_points,
        violations=violations_from_status(msg.status),
        object_renders=msg.object_renders,
        second_look_dropped=msg.second_look_dropped,
        modes=[_mode(m) for m in msg.modes],
        box=box_from_proto(msg.box) if msg.HasField("box") else None,
        box_clipped=msg.box_clipped,
        mask=decode_mask_png(msg.mask_png) if msg.mask_png else None,
    )


def frame_result_from_proto(msg: pb.EstimatePoseResponse) -> FrameResult:
    t = msg.timing
    return FrameResult(
        request_id=msg.request_id,
        objects=[object_result_from_proto(r) for r in msg.results],
        timing=Timing(t.queue_ms, t.preprocess_ms, t.inference_ms, t.total_ms, t.batch_requests, t.batch_particles,
                      t.object_renders),
        params=params_from_proto(msg.params),
        code=status_code(msg.status.code),
        message=msg.status.message,
        violations=violations_from_status(msg.status),
    )


def near_symmetries_from_proto(msg: pb.NearSymmetries) -> NearSymmetries:
    """Raises ValueError for a turn or an axis with the wrong count of numbers."""
    axis = msg.HasField("free_axis")
    return NearSymmetries(
        turns=np.stack([_transform_from_proto(T) for T in msg.turns]) if msg.turns else np.zeros((0, 4, 4)),
        displacement=tuple(msg.displacement),
        free_axis=axis_from_proto(msg.free_axis) if axis else None,
        free_axis_displacement=msg.free_axis_displacement if axis else None,
        tolerance=msg.tolerance,
    )


def object_info_from_proto(msg: pb.ObjectInfo) -> ObjectInfo:
    return ObjectInfo(
        object_id=msg.object_id, name=msg.name, diameter=msg.diameter, symmetric=msg.symmetric,
        bbox_min=np.array(msg.bbox_min, dtype=np.float64), bbox_size=np.array(msg.bbox_size, dtype=np.float64),
        cloud_points=msg.cloud_points,
        near_symmetries=near_symmetries_from_proto(msg.near_symmetries) if msg.HasField("near_symmetries") else None,
    )


def server_info_from_proto(msg: pb.ServerInfo) -> ServerInfo:
    lim = msg.limits
    return ServerInfo(
        server_version=msg.server_version,
        model_name=msg.model.name,
        model_version=msg.model.version,
        model_config=json.loads(msg.model.config_json) if msg.model.config_json else {},
        model_metadata=dict(msg.model.metadata),
        device=msg.model.device,
        objects=[object_info_from_proto(o) for o in msg.objects],
        limits=ServerLimits(
            max_particles=lim.max_particles, max_steps=lim.max_steps,
            max_objects_per_request=lim.max_objects_per_request, max_batch_particles=lim.max_batch_particles,
            max_queue_delay_ms=lim.max_queue_delay_ms, max_queue_size=lim.max_queue_size,
            max_receive_message_bytes=lim.max_receive_message_bytes,
            max_send_message_bytes=lim.max_send_message_bytes, min_scene_points=lim.min_scene_points,
            frame_budget_ms=lim.frame_budget_ms,
        ),
        defaults=params_from_proto(msg.defaults),
        tracking_defaults=tracking_from_proto(msg.tracking_defaults),
        protocol_revision=msg.protocol_revision,
        preset=msg.preset,
        mode_tolerances=ModeTolerances(msg.mode_tolerances.rotation_deg, msg.mode_tolerances.translation,
                                       msg.mode_tolerances.residual, msg.mode_tolerances.violation,
                                       msg.mode_tolerances.near_symmetric_only)
        if msg.HasField("mode_tolerances") else None,
    )


def axis_to_dict(axis: Axis | None) -> dict | None:
    """``{"direction": [3], "point": [3]}`` (object frame, metres), or None without an axis."""
    return None if axis is None else {"direction": axis.direction.tolist(), "point": axis.point.tolist()}


def object_info_to_dict(info: ObjectInfo) -> dict:
    """A JSON-ready view of an object (metres, object frame; each near-symmetry a 4×4 nested list,
    near_symmetries null from a server before revision 7)."""
    near = info.near_symmetries
    return {
        "object_id": info.object_id, "name": info.name, "diameter": info.diameter, "symmetric": info.symmetric,
        "bbox_min": info.bbox_min.tolist(), "bbox_size": info.bbox_size.tolist(), "cloud_points": info.cloud_points,
        "near_symmetries": None if near is None else {
            "turns": near.turns.tolist(), "displacement": list(near.displacement),
            "free_axis": axis_to_dict(near.free_axis), "free_axis_displacement": near.free_axis_displacement,
            "tolerance": near.tolerance,
        },
    }


def result_to_dict(result: FrameResult) -> dict:
    """A JSON-ready view of a frame's result (rotations row-major, metres)."""
    def hyp(h: Hypothesis) -> dict:
        return {"rank": h.rank, "R": h.R.reshape(9).tolist(), "t": h.t.tolist(),
                "rank_key": h.rank_key, "rank_key_kind": h.rank_key_kind, "score_norm": h.score_norm,
                "denoising_error": h.denoising_error, "latent_distance": h.latent_distance,
                "free_space_violation": h.free_space_violation, "fit_residual": h.fit_residual}

    def mode(m: Mode) -> dict:
        return {"rank": m.rank, "R": m.R.reshape(9).tolist(), "t": m.t.tolist(), "rank_key": m.rank_key,
                "hypothesis_rank": m.hypothesis_rank, "support": m.support, "fit_residual": m.fit_residual,
                "free_space_violation": m.free_space_violation,
                "indistinguishable_from": list(m.indistinguishable_from), "free_axis": axis_to_dict(m.free_axis),
                "indistinguishable_left_out": m.indistinguishable_left_out}

    def obj(o: ObjectResult) -> dict:
        return {
            "object_id": o.object_id, "instance": o.instance,
            "status": {"code": o.code.name, "message": o.message,
                       "violations": [{"field": v.field, "description": v.description} for v in o.violations]},
            "tracking": o.tracking, "scene_points": o.scene_points, "second_look_dropped": o.second_look_dropped,
            "selected": hyp(o.best) if o.best else None,
            "hypotheses": [hyp(h) for h in o.hypotheses],
            "modes": [mode(m) for m in o.modes],
            # [x, y, width, height] in pixels, as clipped to the image; null for a mask query
            "box": None if o.box is None else [o.box.x, o.box.y, o.box.width, o.box.height],
            "box_clipped": o.box_clipped,
            "mask_returned": o.mask is not None,
        }

    return {
        "request_id": result.request_id,
        "status": {"code": result.code.name, "message": result.message},
        "params": {k: getattr(result.params, k) for k in InferenceParams.__dataclass_fields__},
        "timing": {k: getattr(result.timing, k) for k in Timing.__dataclass_fields__},
        "objects": [obj(o) for o in result.objects],
    }

