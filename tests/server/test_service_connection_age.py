"""`max_connection_age_s`: the server closes connections older than that (GOAWAY), so that
long-lived clients reconnect, re-resolve the name and so reach pods added since."""
from __future__ import annotations

import math
import threading

import grpc
import pytest

from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from server.app import connection_age_options
from server.settings import ConfigError, ServerConfig

READY = grpc.ChannelConnectivity.READY


def test_an_aged_connection_is_closed_and_the_next_call_reconnects(make_server):
    server = make_server(max_connection_age_s=1.0, grace_s=1.0)
    states: list[grpc.ChannelConnectivity] = []
    changed = threading.Condition()

    def record(state):
        with changed:
            states.append(state)
            changed.notify_all()

    def wait_until(condition) -> None:
        with changed:
            # Generous: it only guards against a hang (a server without the setting never closes).
            assert changed.wait_for(lambda: condition(states), timeout=60), states

    def left_ready(seen) -> bool:
        return READY in seen and any(s != READY for s in seen[seen.index(READY):])

    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        channel.subscribe(record, try_to_connect=False)
        stub = pb_grpc.PoseEstimatorStub(channel)
        assert stub.ListObjects(pb.ListObjectsRequest(), timeout=30).objects
        wait_until(left_ready)  # the server closed the connection: the channel went idle
        closed_at = len(states)
        assert stub.ListObjects(pb.ListObjectsRequest(), timeout=30).objects  # over a new connection
        wait_until(lambda seen: READY in seen[closed_at:])
        channel.unsubscribe(record)


def test_the_age_maps_to_grpc_options_and_is_off_by_default():
    assert connection_age_options(ServerConfig()) == []
    assert connection_age_options(ServerConfig(max_connection_age_s=300, grace_s=10)) == [
        ("grpc.max_connection_age_ms", 300_000), ("grpc.max_connection_age_grace_ms", 10_000)]
    # gRPC takes C ints of milliseconds, and 0 ms would mean "at once": both ends are clamped.
    assert connection_age_options(ServerConfig(max_connection_age_s=1e-6, grace_s=1e9)) == [
        ("grpc.max_connection_age_ms", 1), ("grpc.max_connection_age_grace_ms", 2**31 - 1)]


@pytest.mark.parametrize("value", [-1.0, math.inf, math.nan])
def test_a_negative_or_non_finite_age_is_refused(value):
    with pytest.raises(ConfigError, match="max_connection_age_s must be ≥ 0"):
        ServerConfig(max_connection_age_s=value)
