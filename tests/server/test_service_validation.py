"""Request checks: every refusal names its field; object problems stay on the object."""
from __future__ import annotations

import dataclasses
import io
import math

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from client.convert import encode_mask
from client.stubs import pose_estimator_pb2 as pb
from model.data.pointcloud import CameraIntrinsics
from server.validation import (
    Defaults,
    Limits,
    RequestError,
    TrackingDefaults,
    decode_depth,
    decode_mask,
    prepare_frame,
    resolve_params,
    resolve_tracking,
)

K = CameraIntrinsics(100.0, 100.0, 4.0, 3.0, 8, 6)
DEFAULTS = Defaults(particles=4, steps=10, render_interval=1, selection="score", num_hypotheses=0, max_modes=0)
LIMITS = Limits(max_particles=16, max_steps=50, max_objects_per_request=4, max_batch_particles=32, min_scene_points=4)


def fields(error: RequestError) -> list[str]:
    return [f for f, _ in error.violations]


def depth_msg(values: np.ndarray, unit=pb.DEPTH_UNIT_MILLIMETRE, scale: float = 0.0) -> pb.DepthImage:
    encoding = pb.DEPTH_ENCODING_UINT16 if values.dtype == np.uint16 else pb.DEPTH_ENCODING_FLOAT32
    return pb.DepthImage(encoding=encoding, unit=unit, scale=scale, data=values.tobytes())


def test_depth_in_millimetres_with_a_bop_scale_becomes_metres():
    values = np.full((6, 8), 5000, np.uint16)
    depth = decode_depth(depth_msg(values, scale=0.1), K)
    np.testing.assert_allclose(depth, 0.5)
    metres = decode_depth(depth_msg(np.full((6, 8), 0.25, np.float32), unit=pb.DEPTH_UNIT_METRE), K)
    np.testing.assert_allclose(metres, 0.25)


def test_depth_byte_count_is_checked_against_the_intrinsics():
    with pytest.raises(RequestError) as e:
        decode_depth(depth_msg(np.zeros((5, 8), np.uint16)), K)
    assert fields(e.value) == ["depth.data"]
    assert "80 bytes" in e.value.message and "96" in e.value.message


@pytest.mark.parametrize("bad", [np.nan, np.inf, -0.5])
def test_float_depth_refuses_nan_inf_and_negative(bad):
    values = np.full((6, 8), 0.5, np.float32)
    values[2, 3] = bad
    with pytest.raises(RequestError) as e:
        decode_depth(depth_msg(values, unit=pb.DEPTH_UNIT_METRE), K)
    assert fields(e.value) == ["depth.data"] and "1 values" in e.value.message


def test_depth_unit_and_encoding_have_no_silent_default():
    msg = pb.DepthImage(data=bytes(96))
    with pytest.raises(RequestError) as e:
        decode_depth(msg, K)
    assert fields(e.value) == ["depth.encoding", "depth.unit"]


@settings(max_examples=25, deadline=None, derandomize=True)
@given(arrays(np.bool_, (6, 8)), st.sampled_from(["png", "raw"]))
def test_masks_round_trip_through_both_encodings(mask, encoding):
    np.testing.assert_array_equal(decode_mask(encode_mask(mask, encoding), K, "objects[0].mask"), mask)


def png_bytes(array: np.ndarray, mode: str | None = None) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array, mode=mode).save(buffer, format="PNG")
    return buffer.getvalue()


@pytest.mark.parametrize("mask, expected", [
    (pb.Mask(raw=bytes(47)), "47 bytes"),
    (pb.Mask(png=png_bytes(np.zeros((5, 8), np.uint8))), "8 × 5"),
    (pb.Mask(png=png_bytes(np.zeros((6, 8, 3), np.uint8))), "single-channel"),
    (pb.Mask(png=b"not a png at all"), "not a readable PNG"),
    (pb.Mask(), "no mask"),
])
def test_malformed_masks_are_refused_naming_the_field(mask, expected):
    with pytest.raises(RequestError) as e:
        decode_mask(mask, K, "objects[2].mask")
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert fields(e.value)[0].startswith("objects[2].mask")
    assert expected in e.value.message


def test_params_take_defaults_and_a_seed():
    params, max_modes = resolve_params(pb.InferenceParams(), DEFAULTS, LIMITS)
    assert (params.particles, params.steps, params.render_interval, params.selection) == (4, 10, 1, "score")
    assert params.num_hypotheses == 0 and max_modes == 0
    explicit, _ = resolve_params(pb.InferenceParams(particles=8, selection=pb.SELECTION_RULE_LATENT, num_hypotheses=2,
                                                    seed=7), DEFAULTS, LIMITS)
    assert (explicit.particles, explicit.selection, explicit.num_hypotheses, explicit.seed) == (8, "latent", 2, 7)


def test_max_modes_takes_the_servers_default_where_zero_and_a_negative_count_is_refused_naming_it():
    assert resolve_params(pb.InferenceParams(), dataclasses.replace(DEFAULTS, max_modes=3), LIMITS)[1] == 3
    assert resolve_params(pb.InferenceParams(max_modes=2), dataclasses.replace(DEFAULTS, max_modes=3), LIMITS)[1] == 2
    with pytest.raises(RequestError) as e:
        resolve_params(pb.InferenceParams(max_modes=-1), DEFAULTS, LIMITS)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert fields(e.value) == ["params.max_modes"]


def test_params_beyond_limits_are_all_reported():
    msg = pb.InferenceParams(particles=17, steps=51, render_interval=60, num_hypotheses=20)
    with pytest.raises(RequestError) as e:
        resolve_params(msg, DEFAULTS, LIMITS)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert fields(e.value) == ["params.particles", "params.steps", "params.render_interval", "params.num_hypotheses"]


def test_tracking_options_take_the_servers_defaults_where_zero_and_refuse_bad_ratios():
    params, _ = resolve_params(pb.InferenceParams(steps=40), DEFAULTS, LIMITS)
    defaults = TrackingDefaults(start_time=0.15, lost_score_ratio=math.inf, lost_fit_ratio=1.5)
    settings_ = resolve_tracking(pb.TrackingOptions(warm_start=True), params, defaults, LIMITS)
    # The steps follow the full search's step density: ceil(0.15 × 40).
    assert (settings_.start_time, settings_.steps, settings_.lost_score_ratio, settings_.lost_fit_ratio) == \
        (0.15, 6, math.inf, 1.5)
    own = resolve_tracking(pb.TrackingOptions(lost_score_ratio=3, lost_fit_ratio=math.inf), params, defaults, LIMITS)
    assert (own.lost_score_ratio, own.lost_fit_ratio) == (3, math.inf)
    with pytest.raises(RequestError) as e:
        resolve_tracking(pb.TrackingOptions(start_time=1.5, lost_score_ratio=-1, lost_fit_ratio=math.nan), params,
                         defaults, LIMITS)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert fields(e.value) == ["tracking.start_time", "tracking.lost_score_ratio", "tracking.lost_fit_ratio"]


def request(objects: list[pb.ObjectQuery], depth: np.ndarray | None = None, **params) -> pb.EstimatePoseRequest:
    depth = np.full((6, 8), 500, np.uint16) if depth is None else depth
    return pb.EstimatePoseRequest(
        depth=depth_msg(depth), intrinsics=pb.CameraIntrinsics(fx=100, fy=100, cx=4, cy=3, width=8, height=6),
        objects=objects, params=pb.InferenceParams(**params))


def query(obj_id: int, mask: np.ndarray | None = None, instance: int = 0) -> pb.ObjectQuery:
    mask = np.ones((6, 8), bool) if mask is None else mask
    return pb.ObjectQuery(object_id=obj_id, instance=instance, mask=encode_mask(mask))


def test_object_problems_stay_on_their_object():
    objects = {1: object()}  # only membership is looked at before the mask
    depth = np.full((6, 8), 500, np.uint16)
    depth[:, 4:] = 0
    holes = np.zeros((6, 8), bool)
    holes[:, 4:] = True
    frame = prepare_frame(request([query(1), query(9), query(1, np.zeros((6, 8), bool), 1), query(1, holes, 2)],
                                  depth), objects, DEFAULTS, LIMITS)
    ok, unknown, empty, no_depth = frame.objects
    assert ok.error is None and ok.scene_points.shape == (24, 3)
    assert unknown.error.code == grpc.StatusCode.NOT_FOUND and fields(unknown.error) == ["objects[1].object_id"]
    assert empty.error.code == grpc.StatusCode.INVALID_ARGUMENT and "no pixel" in empty.error.message
    assert no_depth.error.code == grpc.StatusCode.FAILED_PRECONDITION
    assert "0 of the 24 masked pixels" in no_depth.error.message


def test_frame_problems_fail_the_frame():
    with pytest.raises(RequestError) as e:
        prepare_frame(request([]), {}, DEFAULTS, LIMITS)
    assert fields(e.value) == ["objects"]
    with pytest.raises(RequestError) as e:
        prepare_frame(request([query(1, instance=i) for i in range(5)]), {1: object()}, DEFAULTS, LIMITS)
    assert fields(e.value) == ["objects"] and "limit of 4" in e.value.message
    with pytest.raises(RequestError) as e:
        prepare_frame(request([query(1), query(1)]), {1: object()}, DEFAULTS, LIMITS)
    assert fields(e.value) == ["objects[1]"] and "instance" in e.value.message
    with pytest.raises(RequestError) as e:  # 3 objects × 16 particles > one batch of 32
        prepare_frame(request([query(1, instance=i) for i in range(3)], particles=16), {1: object()}, DEFAULTS, LIMITS)
    assert fields(e.value) == ["params.particles"] and "exceed one batch" in e.value.message


def test_rich_status_carries_the_field_violations_and_retry_delay():
    status = RequestError(grpc.StatusCode.RESOURCE_EXHAUSTED, "full", [("a.b", "bad")], retry_delay_s=0.25).to_status()
    from client.convert import violations_from_status
    assert status.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]
    assert [(v.field, v.description) for v in violations_from_status(status)] == [("a.b", "bad")]
    assert len(status.details) == 2
