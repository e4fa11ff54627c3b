"""PoseClient's lb_policy: with round_robin, calls spread over every address the target resolves
to, as they must over the pods behind a headless Service; gRPC's default keeps them on one."""
from __future__ import annotations

from collections import Counter
from concurrent import futures

import grpc
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from client.api import PoseClient


class CountingHealth(health.HealthServicer):
    def __init__(self, name: str, calls: Counter):
        super().__init__()
        self.name, self.calls = name, calls
        self.set("", health_pb2.HealthCheckResponse.SERVING)

    def Check(self, request, context):
        self.calls[self.name] += 1
        return super().Check(request, context)


@pytest.fixture
def replicas():
    """Two health-only servers standing in for two pods; yields their ports and a per-server call count."""
    calls: Counter = Counter()
    servers, ports = [], []
    for name in ("a", "b"):
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        health_pb2_grpc.add_HealthServicer_to_server(CountingHealth(name, calls), server)
        ports.append(server.add_insecure_port("127.0.0.1:0"))
        server.start()
        servers.append(server)
    yield ports, calls
    for server in servers:
        server.stop(0)


def both_addresses(ports: list[int]) -> str:
    # What DNS gives for a headless Service: one name, every ready pod's address.
    return "ipv4:" + ",".join(f"127.0.0.1:{p}" for p in ports)


def test_round_robin_spreads_calls_over_every_replica(replicas):
    ports, calls = replicas
    with PoseClient(both_addresses(ports), timeout=10, lb_policy="round_robin") as client:
        for _ in range(40):
            assert client.health() == "SERVING"
            if len(calls) == 2 and min(calls.values()) >= 5:
                break
    assert set(calls) == {"a", "b"} and min(calls.values()) >= 5, calls


def test_default_policy_keeps_every_call_on_one_replica(replicas):
    ports, calls = replicas
    with PoseClient(both_addresses(ports), timeout=10) as client:
        for _ in range(20):
            assert client.health() == "SERVING"
    assert len(calls) == 1 and sum(calls.values()) == 20, calls


def test_dns_target_with_round_robin(replicas):
    ports, calls = replicas
    with PoseClient(f"dns:///127.0.0.1:{ports[0]}", timeout=10, lb_policy="round_robin") as client:
        assert client.health() == "SERVING"
    assert calls == {"a": 1}
