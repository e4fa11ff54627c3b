"""Bad input over a real socket: each kind of malformed request gets its own status code and a
message naming the field, and the server stays SERVING; random malformed requests (hypothesis)
always get a well-formed error or a valid result, never a crash or a hang."""
from __future__ import annotations

import dataclasses
import io
import math

import grpc
import numpy as np
import pytest
from google.rpc import error_details_pb2
from grpc_status import rpc_status
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from client import PoseClient
from client.api import SERVICE
from client.convert import decode_mask_png, encode_mask, frame_to_proto
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from server.app import PoseServer
from service_helpers import frame_of, render

MAX_BYTES = 100_000  # the server's message cap here: a 160 × 120 float32 frame (77 kB) fits
CALL_S = 30  # every call's deadline: a hang fails the test instead of stalling it
INVALID, NOT_FOUND, PRECONDITION = (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
                                    grpc.StatusCode.FAILED_PRECONDITION)


@pytest.fixture(scope="module")
def small_server(base_config):
    """Tight limits, so that random requests hit them and valid ones cost a few milliseconds."""
    server = PoseServer(dataclasses.replace(
        base_config, max_particles=4, max_steps=4, default_particles=2, default_steps=2, max_objects_per_request=3,
        max_batch_particles=12, max_receive_message_bytes=MAX_BYTES, metrics_port=-1, min_scene_points=4))
    server.start()
    assert server.ready.wait(30)
    yield server
    server.stop(grace=0)


@pytest.fixture(scope="module")
def stub(small_server):
    with grpc.insecure_channel(f"127.0.0.1:{small_server.port}") as channel:
        yield pb_grpc.PoseEstimatorStub(channel)


@pytest.fixture(scope="module")
def health(small_server):
    with PoseClient(f"127.0.0.1:{small_server.port}", timeout=CALL_S) as c:
        yield lambda: c.health(SERVICE)


def bad_request_fields(status) -> list[str]:
    fields = []
    for detail in status.details:
        if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad = error_details_pb2.BadRequest()
            detail.Unpack(bad)
            fields += [v.field for v in bad.field_violations]
    return fields


def png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def negative_height_suffix() -> bytes:
    """Wire bytes that set ``intrinsics.height`` to −1 as a client with signed integers encodes
    it (a 10-byte varint): protobuf merges them into the request they follow."""
    inner = _varint(6 << 3) + _varint(-1 & (2**64 - 1))
    return _varint(3 << 3 | 2) + _varint(len(inner)) + inner


def _depth_float(r, value):
    depth = np.frombuffer(r.depth.data, "<u2").astype("<f4")
    depth[depth.size // 2] = value
    r.depth.encoding, r.depth.data = pb.DEPTH_ENCODING_FLOAT32, depth.tobytes()


def _no_depth_under_mask(r, view):
    r.objects[0].mask.CopyFrom(encode_mask(view.depth_mm == 0))


# (name, change to a valid request, where the error shows: "call" or "object", code, field)
CASES = [
    ("zero width", lambda r, v: setattr(r.intrinsics, "width", 0), "call", INVALID, "intrinsics.width"),
    ("huge width", lambda r, v: setattr(r.intrinsics, "width", 100_000), "call", INVALID, "intrinsics.width"),
    ("depth bytes ≠ width × height × 2", lambda r, v: setattr(r.depth, "data", r.depth.data[:-2]),
     "call", INVALID, "depth.data"),
    ("uint16 bytes declared float32", lambda r, v: setattr(r.depth, "encoding", pb.DEPTH_ENCODING_FLOAT32),
     "call", INVALID, "depth.data"),
    ("unknown depth encoding", lambda r, v: setattr(r.depth, "encoding", 9), "call", INVALID, "depth.encoding"),
    ("no depth unit", lambda r, v: setattr(r.depth, "unit", pb.DEPTH_UNIT_UNSPECIFIED), "call", INVALID, "depth.unit"),
    ("NaN depth", lambda r, v: _depth_float(r, np.nan), "call", INVALID, "depth.data"),
    ("infinite depth", lambda r, v: _depth_float(r, np.inf), "call", INVALID, "depth.data"),
    ("negative depth", lambda r, v: _depth_float(r, -1.0), "call", INVALID, "depth.data"),
    ("scale that overflows float32", lambda r, v: setattr(r.depth, "scale", 1e300), "call", INVALID, "depth.data"),
    ("negative scale", lambda r, v: setattr(r.depth, "scale", -1.0), "call", INVALID, "depth.scale"),
    ("fx = 0", lambda r, v: setattr(r.intrinsics, "fx", 0.0), "call", INVALID, "intrinsics.fx"),
    ("fy = NaN", lambda r, v: setattr(r.intrinsics, "fy", math.nan), "call", INVALID, "intrinsics.fy"),
    ("fx tiny enough to overflow the cloud", lambda r, v: setattr(r.intrinsics, "fx", 1e-30),
     "call", INVALID, "intrinsics.fx"),
    ("cx left of the image", lambda r, v: setattr(r.intrinsics, "cx", -5.0), "call", INVALID, "intrinsics.cx"),
    ("cy infinite", lambda r, v: setattr(r.intrinsics, "cy", math.inf), "call", INVALID, "intrinsics.cy"),
    ("particles over the limit", lambda r, v: setattr(r.params, "particles", 5), "call", INVALID, "params.particles"),
    ("steps over the limit", lambda r, v: setattr(r.params, "steps", 10**6), "call", INVALID, "params.steps"),
    ("k beyond steps", lambda r, v: (setattr(r.params, "steps", 3), setattr(r.params, "render_interval", 4)),
     "call", INVALID, "params.render_interval"),
    ("more hypotheses than particles", lambda r, v: setattr(r.params, "num_hypotheses", 3),
     "call", INVALID, "params.num_hypotheses"),
    ("unknown selection rule", lambda r, v: setattr(r.params, "selection", 7), "call", INVALID, "params.selection"),
    ("no object query", lambda r, v: r.ClearField("objects"), "call", INVALID, "objects"),
    ("raw mask of another size", lambda r, v: r.objects[0].mask.CopyFrom(pb.Mask(raw=bytes(100))),
     "object", INVALID, "objects[0].mask.raw"),
    ("PNG mask of another size", lambda r, v: r.objects[0].mask.CopyFrom(pb.Mask(png=png(np.ones((12, 16), np.uint8)))),
     "object", INVALID, "objects[0].mask.png"),
    ("malformed PNG", lambda r, v: r.objects[0].mask.CopyFrom(pb.Mask(png=b"\x89PNG\r\n\x1a\n" + bytes(40))),
     "object", INVALID, "objects[0].mask.png"),
    ("colour PNG mask", lambda r, v: r.objects[0].mask.CopyFrom(pb.Mask(png=png(np.zeros((120, 160, 3), np.uint8)))),
     "object", INVALID, "objects[0].mask.png"),
    ("neither mask nor box", lambda r, v: r.objects[0].ClearField("mask"), "object", INVALID, "objects[0]"),
    ("a mask without an encoding", lambda r, v: (r.objects[0].ClearField("mask"), r.objects[0].mask.SetInParent()),
     "object", INVALID, "objects[0].mask"),
    ("empty mask", lambda r, v: r.objects[0].mask.CopyFrom(encode_mask(np.zeros((120, 160), bool))),
     "object", INVALID, "objects[0].mask"),
    ("no valid depth under the mask", lambda r, v: _no_depth_under_mask(r, v), "object", PRECONDITION,
     "objects[0].mask"),
    ("unknown object id", lambda r, v: setattr(r.objects[0], "object_id", 77), "object", NOT_FOUND,
     "objects[0].object_id"),
]


@pytest.mark.parametrize("name, change, where, code, field", CASES, ids=[c[0] for c in CASES])
def test_each_bad_input_gets_its_code_and_names_its_field(small_server, stub, health, name, change, where, code,
                                                          field):
    view = render(small_server)
    request = frame_to_proto(frame_of(view))
    request.params.particles = 2
    change(request, view)
    if where == "call":
        with pytest.raises(grpc.RpcError) as e:
            stub.EstimatePose(request, timeout=CALL_S)
        status = rpc_status.from_call(e.value)
        assert e.value.code() == code
        assert bad_request_fields(status) == [field] and field in status.message
    else:
        response = stub.EstimatePose(request, timeout=CALL_S)
        (result,) = response.results
        assert result.status.code == code.value[0] and not result.hypotheses
        assert bad_request_fields(result.status) == [field] and field in result.status.message
    assert health() == "SERVING"


def test_a_negative_dimension_on_the_wire_is_refused_naming_the_field(small_server, health):
    request = frame_to_proto(frame_of(render(small_server)))
    with grpc.insecure_channel(f"127.0.0.1:{small_server.port}") as channel:
        call = channel.unary_unary("/particlepose.v1.PoseEstimator/EstimatePose", request_serializer=None,
                                   response_deserializer=pb.EstimatePoseResponse.FromString)
        with pytest.raises(grpc.RpcError) as e:
            call(request.SerializeToString() + negative_height_suffix(), timeout=CALL_S)
    status = rpc_status.from_call(e.value)
    assert e.value.code() == INVALID and bad_request_fields(status) == ["intrinsics.height"]
    assert "-1 sent as uint32" in status.message
    assert health() == "SERVING"


def test_an_oversize_message_is_refused_and_the_server_goes_on(small_server, stub, health):
    request = frame_to_proto(frame_of(render(small_server)))
    request.request_id = "x" * MAX_BYTES
    with pytest.raises(grpc.RpcError) as e:
        stub.EstimatePose(request, timeout=CALL_S)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "larger than max" in e.value.details()
    assert health() == "SERVING"
    request.request_id = "ok"
    assert stub.EstimatePose(request, timeout=CALL_S).results[0].status.code == 0


# -- random malformed requests ------------------------------------------------------------------
# A valid random frame, then a few random corruptions: each corruption is then what the server
# meets, instead of drowning in requests that fail their first check.
W, H = 16, 12
any_float = st.floats(allow_nan=True, allow_infinity=True)
any_size = st.one_of(st.integers(0, 24), st.sampled_from([2**31, 2**32 - 1]))
any_count = st.one_of(st.integers(0, 6), st.sampled_from([2**31, 2**32 - 1]))


@st.composite
def random_masks(draw, width: int = W, height: int = H) -> pb.Mask:
    kind = draw(st.sampled_from(["raw", "png", "bytes", "none", "odd png"]))
    if kind == "raw":
        return pb.Mask(raw=draw(st.binary(max_size=2 * width * height)))
    if kind == "png":
        return pb.Mask(png=png(draw(arrays(np.uint8, (height, width), elements=st.sampled_from([0, 255])))))
    if kind == "odd png":
        shape = (draw(st.integers(1, 20)), draw(st.integers(1, 20))) + draw(st.sampled_from([(), (3,)]))
        return pb.Mask(png=png(draw(arrays(np.uint8, shape))))
    if kind == "bytes":
        return pb.Mask(png=draw(st.binary(max_size=200)))
    return pb.Mask()


@st.composite
def random_boxes(draw, width: int = W, height: int = H) -> pb.Box:
    """Boxes inside the image, reaching out of it, wholly outside it, empty, negative, and at
    int32's ends."""
    corner = st.one_of(st.integers(-8, max(width, height) + 4), st.sampled_from([-2**31, 2**31 - 1]))
    size = st.one_of(st.integers(-3, max(width, height) + 8), st.sampled_from([-2**31, 2**31 - 1]))
    return pb.Box(x=draw(corner), y=draw(corner), width=draw(size), height=draw(size))


def _float_depth(draw, r):
    values = draw(arrays("<f4", W * H, elements=st.one_of(st.floats(0, 2, width=32), st.floats(width=32))))
    r.depth.encoding, r.depth.data = pb.DEPTH_ENCODING_FLOAT32, values.tobytes()


def _set(message, name, strategy):
    return lambda draw, r: setattr(message(r), name, draw(strategy))


def _query(draw, r):
    if r.objects and draw(st.booleans()):
        q = r.objects[draw(st.integers(0, len(r.objects) - 1))]
        q.object_id = draw(st.sampled_from([3, 77, 2**32 - 1, q.object_id]))
        q.instance = draw(st.sampled_from([0, q.instance]))
        region = draw(st.sampled_from(["mask", "box", "none"]))
        if region == "mask":
            q.mask.CopyFrom(draw(random_masks()))
        elif region == "box":
            q.box.CopyFrom(draw(random_boxes()))
        else:
            q.ClearField("region")
    else:
        r.objects.append(pb.ObjectQuery(object_id=draw(st.sampled_from([1, 2, 3])), mask=draw(random_masks())))


def _seed(draw, r):
    r.params.seed = draw(st.integers(0, 2**64 - 1))


CORRUPTIONS = [
    _set(lambda r: r.intrinsics, "width", any_size), _set(lambda r: r.intrinsics, "height", any_size),
    _set(lambda r: r.intrinsics, "fx", any_float), _set(lambda r: r.intrinsics, "fy", any_float),
    _set(lambda r: r.intrinsics, "cx", any_float), _set(lambda r: r.intrinsics, "cy", any_float),
    _set(lambda r: r.depth, "encoding", st.integers(0, 4)), _set(lambda r: r.depth, "unit", st.integers(0, 4)),
    _set(lambda r: r.depth, "scale", any_float), _set(lambda r: r.depth, "data", st.binary(max_size=2 * W * H + 8)),
    _float_depth,
    _set(lambda r: r.params, "particles", any_count), _set(lambda r: r.params, "steps", any_count),
    _set(lambda r: r.params, "render_interval", any_count), _set(lambda r: r.params, "selection", st.integers(0, 4)),
    _set(lambda r: r.params, "num_hypotheses", any_count), _seed, _query,
    lambda draw, r: r.ClearField("objects"),
]
OVERSIZE = lambda draw, r: setattr(r.depth, "data", bytes(MAX_BYTES))  # noqa: E731


@st.composite
def frames(draw, oversize: bool = True) -> pb.EstimatePoseRequest:
    depth = draw(arrays("<u2", W * H, elements=st.one_of(st.just(0), st.integers(200, 1500), st.integers(0, 65535))))
    objects = []
    for instance in range(draw(st.integers(1, 3))):
        query = pb.ObjectQuery(object_id=draw(st.sampled_from([1, 2])), instance=instance,
                               return_mask=draw(st.booleans()))
        if draw(st.booleans()):
            mask = draw(arrays(np.bool_, (H, W), elements=st.booleans())) | draw(st.sampled_from([False, True]))
            query.mask.CopyFrom(encode_mask(mask, draw(st.sampled_from(["png", "raw"]))))
        else:
            query.box.CopyFrom(pb.Box(x=draw(st.integers(0, W - 1)), y=draw(st.integers(0, H - 1)),
                                      width=draw(st.integers(1, W)), height=draw(st.integers(1, H))))
        objects.append(query)
    steps = draw(st.integers(1, 4))
    particles = draw(st.integers(1, 4))
    request = pb.EstimatePoseRequest(
        request_id=draw(st.text(max_size=12)),
        depth=pb.DepthImage(encoding=pb.DEPTH_ENCODING_UINT16, unit=pb.DEPTH_UNIT_MILLIMETRE, data=depth.tobytes(),
                            scale=draw(st.sampled_from([0.0, 1.0, 0.1]))),
        intrinsics=pb.CameraIntrinsics(fx=draw(st.floats(5, 200)), fy=draw(st.floats(5, 200)),
                                       cx=draw(st.floats(0, W)), cy=draw(st.floats(0, H)), width=W, height=H),
        objects=objects,
        params=pb.InferenceParams(particles=particles, steps=steps, render_interval=draw(st.integers(1, steps)),
                                  selection=draw(st.integers(0, 2)), num_hypotheses=draw(st.integers(0, particles))),
    )
    corruptions = CORRUPTIONS + ([OVERSIZE] if oversize else [])
    for corrupt in draw(st.lists(st.sampled_from(corruptions), max_size=3)):
        corrupt(draw, request)
    return request


def check_response(request: pb.EstimatePoseRequest, response: pb.EstimatePoseResponse) -> None:
    """A valid result: one per query, in order, each either estimated or refused on its own."""
    assert response.request_id == request.request_id
    assert len(response.results) == len(request.objects)
    for i, (query, result) in enumerate(zip(request.objects, response.results)):
        assert (result.object_id, result.instance) == (query.object_id, query.instance)
        if result.status.code == 0:
            wanted = response.params.num_hypotheses or response.params.particles
            assert [h.rank for h in result.hypotheses] == list(range(1, wanted + 1))
            for h in result.hypotheses:
                R = np.array(h.pose.rotation).reshape(3, 3)
                assert np.isfinite(R).all() and np.isfinite(h.pose.translation).all()
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-3)
                assert math.isfinite(h.score_norm) and math.isfinite(h.latent_distance)
            assert result.HasField("box") == (query.WhichOneof("region") == "box")
            if query.return_mask:
                size = (request.intrinsics.height, request.intrinsics.width)
                assert decode_mask_png(result.mask_png).shape == size
        else:
            assert result.status.code in (INVALID.value[0], NOT_FOUND.value[0], PRECONDITION.value[0])
            fields = bad_request_fields(result.status)
            assert fields and all(f.startswith(f"objects[{i}]") for f in fields)
            assert fields[0] in result.status.message


def check_refusal(request: pb.EstimatePoseRequest, code: int, status) -> None:
    """A well-formed error: a code the request can explain, and the fields it names."""
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]:
        assert request.ByteSize() > MAX_BYTES  # alone on the server, nothing else fills its queue
        return
    assert code == INVALID.value[0], status
    fields = bad_request_fields(status)
    assert fields and all(f in status.message for f in fields)


# derandomize seeds the examples from a hash of each test, so that every run of `make test` sends
# the same requests and passes or fails alike.
SEEDED = settings(deadline=None, derandomize=True,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@settings(SEEDED, max_examples=60)
@given(request=frames())
def test_random_malformed_requests_get_an_error_or_a_result(small_server, stub, health, request):
    try:
        response = stub.EstimatePose(request, timeout=CALL_S)
    except grpc.RpcError as e:
        status = rpc_status.from_call(e)
        check_refusal(request, e.code().value[0], status if status is not None else e.details())
    else:
        check_response(request, response)
    assert health() == "SERVING"


tracking_options = st.builds(
    pb.TrackingOptions, warm_start=st.booleans(), start_time=st.one_of(st.just(0.0), st.floats(0, 1), any_float),
    steps=any_count, lost_score_ratio=st.one_of(st.just(0.0), any_float),
    lost_fit_ratio=st.one_of(st.just(0.0), any_float))


@settings(SEEDED, max_examples=25)
@given(messages=st.lists(st.builds(pb.StreamEstimatePoseRequest, frame=frames(oversize=False),
                                   tracking=tracking_options), min_size=1, max_size=3))
def test_random_malformed_stream_frames_get_one_answer_each(small_server, stub, health, messages):
    responses = list(stub.StreamEstimatePose(iter(messages), timeout=CALL_S))
    assert len(responses) == len(messages)
    for message, response in zip(messages, responses):
        if response.status.code == 0:
            check_response(message.frame, response)
        else:
            assert response.request_id == message.frame.request_id
            check_refusal(message.frame, response.status.code, response.status)
    assert health() == "SERVING"
