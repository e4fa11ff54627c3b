"""The `workers` limit counts PoseEstimator calls only: with every slot held (open tracking streams,
calls waiting for the model) health checks still answer SERVING, further estimates are refused
with RESOURCE_EXHAUSTED rather than queued, and each slot comes back however its call ends."""
from __future__ import annotations

import threading
from concurrent import futures

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from client.convert import frame_to_proto, tracking_to_proto
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from client.types import TrackingOptions
from server.limits import InFlightLimitInterceptor
from server.metrics import Metrics
from service_helpers import frame_of, raw_stub, render
from service_helpers import hold_model, scrape, wait_for

SERVICE = "particlepose.v1.PoseEstimator"
IN_FLIGHT = ("particlepose_rpcs_in_flight", ())


class HeldStream:
    """A tracking stream that sends one frame, reads its answer and then stays open, saying
    nothing, until ``finish()`` (or the test cancels it or closes its channel)."""

    def __init__(self, server, request_id: str, timeout: float = 120):
        self.hold = threading.Event()
        self.channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
        frame = frame_to_proto(frame_of(render(server), request_id=request_id))
        options = tracking_to_proto(TrackingOptions())

        def frames():
            yield pb.StreamEstimatePoseRequest(frame=frame, tracking=options)
            self.hold.wait(120)

        self.responses = pb_grpc.PoseEstimatorStub(self.channel).StreamEstimatePose(frames(), timeout=timeout)
        first = next(self.responses)
        assert first.request_id == request_id and first.results[0].status.code == 0

    def finish(self) -> list:
        """End the request side; the server's answers to it, once the stream has ended."""
        self.hold.set()
        return list(self.responses)

    def close(self) -> None:
        self.hold.set()
        self.channel.close()


def health_status(server, service: str = "") -> int:
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        # The deadline only guards against a hang: a refused check fails at once, not late.
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service),
                                                         timeout=10).status


def refused(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        call()
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e.value.details()
    return e.value


def test_health_answers_while_streams_hold_every_worker_and_estimates_are_refused(make_server):
    server = make_server(workers=2)
    request = frame_to_proto(frame_of(render(server)))
    streams = []
    try:
        streams = [HeldStream(server, f"s{i}") for i in range(2)]
        for service in ("", SERVICE):
            assert health_status(server, service) == health_pb2.HealthCheckResponse.SERVING
        assert scrape(server)[IN_FLIGHT] == 2
        stub = raw_stub(server)
        error = refused(lambda: stub.EstimatePose(request, timeout=10))
        assert "RPCs in flight 2, limit 2 (the `workers` setting)" in error.details()
        refused(lambda: stub.ListObjects(pb.ListObjectsRequest(), timeout=10))
        refused(lambda: next(stub.StreamEstimatePose(iter([pb.StreamEstimatePoseRequest(frame=request)]), timeout=10)))
        m = scrape(server)
        assert m[("particlepose_errors_total", (("code", "RESOURCE_EXHAUSTED"), ("method", "EstimatePose")))] == 1
        assert m[IN_FLIGHT] == 2  # the refusals took no slot

        # Streams that end give their slots back before the client sees the end: no waiting.
        assert [s.finish() for s in streams] == [[], []]
        assert scrape(server)[IN_FLIGHT] == 0
        assert stub.EstimatePose(request, timeout=30).results[0].status.code == 0
        assert health_status(server) == health_pb2.HealthCheckResponse.SERVING
    finally:
        for s in streams:
            s.close()


def test_a_unary_call_waiting_for_the_model_holds_its_slot_until_it_returns(make_server):
    server = make_server(workers=1, max_queue_delay_ms=0.0)
    gate, stub, request, running = hold_model(server)
    try:
        assert health_status(server, SERVICE) == health_pb2.HealthCheckResponse.SERVING
        error = refused(lambda: stub.EstimatePose(request, timeout=10))
        assert "RPCs in flight 1, limit 1 (the `workers` setting)" in error.details()
        refused(lambda: stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=10))
        assert gate.ran == []  # refused, not queued behind the held call
    finally:
        gate.release.set()
    assert running.result().results[0].status.code == 0
    assert stub.EstimatePose(request, timeout=30).results[0].status.code == 0
    assert gate.ran == [1, 1]
    assert scrape(server)[IN_FLIGHT] == 0


def test_invalid_requests_give_their_slot_back(make_server):
    server = make_server(workers=1)
    stub = raw_stub(server)
    bad = frame_to_proto(frame_of(render(server)))
    bad.depth.data = bad.depth.data[:-2]
    for _ in range(3):  # each would be RESOURCE_EXHAUSTED if an aborted call kept its slot
        with pytest.raises(grpc.RpcError) as e:
            stub.EstimatePose(bad, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert scrape(server)[IN_FLIGHT] == 0


@pytest.mark.parametrize("how", ["cancel", "disconnect"])
def test_a_stream_that_the_client_abandons_gives_its_slot_back(make_server, how):
    server = make_server(workers=1)
    stream = HeldStream(server, "held")
    stub = raw_stub(server)
    request = frame_to_proto(frame_of(render(server)))
    try:
        refused(lambda: stub.EstimatePose(request, timeout=10))
        if how == "cancel":
            stream.responses.cancel()
        else:
            stream.channel.close()  # gone without ending its side of the stream
        # The server learns of it asynchronously; the timeout only guards against a hang.
        wait_for(lambda: scrape(server)[IN_FLIGHT] == 0, timeout=30)
        assert stub.EstimatePose(request, timeout=30).results[0].status.code == 0
    finally:
        stream.close()


# -- the interceptor alone, on a plain gRPC server -------------------------------------------------
@pytest.fixture
def plain_server():
    """A server with one slot and handlers that fail, abort or stream without end."""
    limit = InFlightLimitInterceptor(1, Metrics())
    release = threading.Event()

    def hold(request, context):
        release.wait(30)
        return b"held"

    def fail(request, context):
        raise RuntimeError("bug")

    def abort(request, context):
        context.abort(grpc.StatusCode.FAILED_PRECONDITION, "no")

    def fail_mid_stream(requests, context):
        yield next(requests)
        raise RuntimeError("bug")

    def endless(request, context):
        while True:
            yield request

    handlers = {"Hold": grpc.unary_unary_rpc_method_handler(hold),
                "Fail": grpc.unary_unary_rpc_method_handler(fail),
                "Abort": grpc.unary_unary_rpc_method_handler(abort),
                "FailMidStream": grpc.stream_stream_rpc_method_handler(fail_mid_stream),
                "Endless": grpc.unary_stream_rpc_method_handler(endless)}
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), interceptors=[limit])
    server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler("test.Limited", handlers)])
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        yield limit, channel, release
    finally:
        release.set()
        channel.close()
        server.stop(0).wait()


def test_calls_that_raise_or_abort_give_their_slot_back(plain_server):
    limit, channel, release = plain_server
    for method, code in (("Fail", grpc.StatusCode.UNKNOWN), ("Abort", grpc.StatusCode.FAILED_PRECONDITION)):
        for _ in range(2):
            with pytest.raises(grpc.RpcError) as e:
                channel.unary_unary(f"/test.Limited/{method}")(b"x", timeout=10)
            assert e.value.code() == code
            assert limit.in_flight == 0
    stream = channel.stream_stream("/test.Limited/FailMidStream")(iter([b"a", b"b"]), timeout=10)
    assert next(stream) == b"a"
    with pytest.raises(grpc.RpcError) as e:
        next(stream)
    assert e.value.code() == grpc.StatusCode.UNKNOWN
    assert limit.in_flight == 0


def test_a_cancelled_endless_stream_gives_its_slot_back(plain_server):
    limit, channel, release = plain_server
    stream = channel.unary_stream("/test.Limited/Endless")(b"x", timeout=30)
    assert next(stream) == b"x"
    assert limit.in_flight == 1
    with pytest.raises(grpc.RpcError) as e:
        channel.unary_unary("/test.Limited/Hold")(b"x", timeout=10)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    stream.cancel()
    wait_for(lambda: limit.in_flight == 0, timeout=30)
    held = channel.unary_unary("/test.Limited/Hold").future(b"x", timeout=30)
    wait_for(lambda: limit.in_flight == 1, timeout=30)
    release.set()
    assert held.result() == b"held"
