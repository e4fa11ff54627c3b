"""Health (NOT_SERVING until warmed up, and on shutdown), reflection, and grpcurl as a
standard third-party client."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import grpc
import pytest
from google.protobuf import descriptor_pool
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from client import PoseClient, PoseServiceError
from service_helpers import frame_of, render

GRPCURL = shutil.which("grpcurl") or str(Path(sys.executable).parent / "grpcurl")
SERVICE = "particlepose.v1.PoseEstimator"


def hold_warmup(server) -> threading.Event:
    """Make the server's warm-up wait until the returned event is set."""
    release = threading.Event()
    original = server.estimator.estimate_batch

    def held(requests):
        release.wait(30)
        return original(requests)

    server.estimator.estimate_batch = held
    return release


def test_not_serving_until_warmed_up_then_serving(make_server):
    server = make_server(start=False)
    release = hold_warmup(server)
    server.start()
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as c:
        assert c.health() == "NOT_SERVING"
        assert c.health(SERVICE) == "NOT_SERVING"
        with pytest.raises(PoseServiceError) as e:
            c.estimate(frame_of(render(server)))
        assert e.value.code == grpc.StatusCode.UNAVAILABLE and "warming up" in e.value.message
        release.set()
        c.wait_until_serving(timeout=30)
        assert c.health() == "SERVING" and c.health(SERVICE) == "SERVING"
        assert c.estimate(frame_of(render(server))).ok


def test_a_failed_warmup_keeps_the_server_not_serving_and_asks_to_shut_down(make_server):
    server = make_server(start=False)

    def broken(requests):
        raise RuntimeError("CUDA out of memory")

    server.estimator.estimate_batch = broken
    server.start()
    assert server.shutdown_requested.wait(10)
    assert "out of memory" in str(server.warmup_error)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as c:
        assert c.health(SERVICE) == "NOT_SERVING"


def test_not_serving_on_shutdown(make_server):
    server = make_server()
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    watch = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(service=SERVICE), timeout=20)
    assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
    stopper = threading.Thread(target=server.stop, kwargs={"grace": 1.0})
    stopper.start()
    assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
    stopper.join(10)
    channel.close()


def test_reflection_lists_the_services_and_their_descriptors(server):
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    database = ProtoReflectionDescriptorDatabase(channel)
    services = set(database.get_services())
    assert {SERVICE, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"} <= services
    pool = descriptor_pool.DescriptorPool(database)
    methods = [m.name for m in pool.FindServiceByName(SERVICE).methods]
    assert methods == ["EstimatePose", "StreamEstimatePose", "ListObjects", "GetServerInfo"]
    # Dependencies resolve too: the per-object status is a google.rpc.Status.
    result = pool.FindMessageTypeByName("particlepose.v1.ObjectResult")
    assert result.fields_by_name["status"].message_type.full_name == "google.rpc.Status"
    channel.close()


def grpcurl(*args: str) -> str:
    out = subprocess.run([GRPCURL, "-plaintext", *args], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_grpcurl_lists_the_service_calls_health_and_the_api(server):
    address = f"127.0.0.1:{server.port}"
    listed = grpcurl(address, "list").split()
    assert SERVICE in listed and "grpc.health.v1.Health" in listed
    assert json.loads(grpcurl("-d", '{"service": ""}', address, "grpc.health.v1.Health/Check")) == {"status": "SERVING"}
    described = grpcurl(address, "describe", SERVICE)
    assert "rpc StreamEstimatePose ( stream .particlepose.v1.StreamEstimatePoseRequest )" in described
    objects = json.loads(grpcurl(address, "particlepose.v1.PoseEstimator/ListObjects"))["objects"]
    assert [o["name"] for o in objects] == ["box", "cylinder"]
    info = json.loads(grpcurl(address, "particlepose.v1.PoseEstimator/GetServerInfo"))
    assert info["model"]["name"] == "tiny"
