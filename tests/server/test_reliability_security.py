"""Security: TLS and mutual TLS with generated certificates, the optional bearer token, loopback
by default, checkpoints that cannot run code, message size caps, and requests that cannot reach
the filesystem."""
from __future__ import annotations

import argparse
import ipaddress
import os
import pickle
import sys
import threading
from pathlib import Path

import grpc
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from client import PoseClient, PoseServiceError, TlsConfig
from client import cli as client_cli
from client.convert import frame_to_proto
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from server import app
from server.auth import TOKEN_ENV
from server.settings import ConfigError, ServerConfig
from service_helpers import frame_of, render
from service_helpers import scrape

TOKEN = "s3cr3t-Token_0123456789"


# -- TLS ---------------------------------------------------------------------------------------
def test_mutual_tls_refuses_a_client_certificate_from_another_ca(make_server, pki):
    server = make_server(tls_cert=str(pki["server"]), tls_key=str(pki["server_key"]), tls_client_ca=str(pki["ca"]))
    rogue = TlsConfig(ca=pki["ca"], cert=pki["rogue_client"], key=pki["rogue_client_key"])
    with PoseClient(f"127.0.0.1:{server.port}", tls=rogue, timeout=3) as c:
        with pytest.raises(PoseServiceError) as e:
            c.list_objects()
        assert e.value.code == grpc.StatusCode.UNAVAILABLE
    trusted = TlsConfig(ca=pki["ca"], cert=pki["client"], key=pki["client_key"])
    with PoseClient(f"127.0.0.1:{server.port}", tls=trusted, timeout=10) as c:
        assert c.estimate(frame_of(render(server))).ok


def test_a_client_refuses_a_server_its_ca_did_not_sign(make_server, pki):
    server = make_server(tls_cert=str(pki["server"]), tls_key=str(pki["server_key"]))
    with PoseClient(f"127.0.0.1:{server.port}", tls=TlsConfig(ca=pki["rogue_ca"]), timeout=3) as c:
        with pytest.raises(PoseServiceError) as e:
            c.health()
        assert e.value.code == grpc.StatusCode.UNAVAILABLE


# -- bearer token ------------------------------------------------------------------------------
@pytest.fixture(params=["flag", "file", "env"])
def token_server(request, make_server, tmp_path, monkeypatch):
    """A server that wants TOKEN, given each of the three ways."""
    if request.param == "flag":
        return make_server(auth_token=TOKEN)
    if request.param == "file":
        (tmp_path / "token").write_text(TOKEN + "\n")
        return make_server(auth_token_file=str(tmp_path / "token"))
    monkeypatch.setenv(TOKEN_ENV, TOKEN)
    return make_server()


def _every_rpc(channel: grpc.Channel, request: pb.EstimatePoseRequest, metadata) -> dict[str, grpc.StatusCode]:
    """The outcome of one call of each kind, token or not."""
    stub = pb_grpc.PoseEstimatorStub(channel)
    reflection = reflection_pb2_grpc.ServerReflectionStub(channel)
    calls = {
        "EstimatePose": lambda: stub.EstimatePose(request, timeout=30, metadata=metadata),
        "StreamEstimatePose": lambda: list(stub.StreamEstimatePose(
            iter([pb.StreamEstimatePoseRequest(frame=request)]), timeout=30, metadata=metadata)),
        "ListObjects": lambda: stub.ListObjects(pb.ListObjectsRequest(), timeout=10, metadata=metadata),
        "GetServerInfo": lambda: stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=10, metadata=metadata),
        "reflection": lambda: list(reflection.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10, metadata=metadata)),
        "unknown method": lambda: channel.unary_unary("/particlepose.v1.PoseEstimator/Nope")(
            b"", timeout=10, metadata=metadata),
    }
    outcomes = {}
    for name, call in calls.items():
        try:
            call()
            outcomes[name] = grpc.StatusCode.OK
        except grpc.RpcError as e:
            outcomes[name] = e.code()
            assert TOKEN not in (e.details() or "")
    return outcomes


def test_a_token_server_refuses_calls_without_the_token_but_answers_health(token_server):
    server = token_server
    request = frame_to_proto(frame_of(render(server)))
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        refused = {name: grpc.StatusCode.UNAUTHENTICATED for name in
                   ("EstimatePose", "StreamEstimatePose", "ListObjects", "GetServerInfo", "reflection",
                    "unknown method")}
        assert _every_rpc(channel, request, None) == refused
        assert _every_rpc(channel, request, (("authorization", "Bearer wrong-token"),)) == refused
        assert _every_rpc(channel, request, (("authorization", f"Basic {TOKEN}"),)) == refused
        allowed = _every_rpc(channel, request, (("authorization", f"Bearer {TOKEN}"),))
        assert allowed == {**{name: grpc.StatusCode.OK for name in refused},
                           "unknown method": grpc.StatusCode.UNIMPLEMENTED}
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as anonymous:
        assert anonymous.health() == "SERVING"  # probes need no token
        anonymous.wait_until_serving(timeout=10)
        with pytest.raises(PoseServiceError) as e:
            anonymous.list_objects()
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED and "authorization: Bearer" in e.value.message
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30, token=TOKEN) as c:
        assert c.estimate(frame_of(render(server))).ok and len(list(c.stream([frame_of(render(server))]))) == 1
    m = scrape(server)
    assert m[("particlepose_errors_total", (("code", "UNAUTHENTICATED"), ("method", "EstimatePose")))] == 3


def test_the_in_process_client_of_a_token_server_carries_its_token(make_server, monkeypatch):
    monkeypatch.setenv(TOKEN_ENV, TOKEN)  # as the demo and the benchmark find it in a deployment's shell
    with app.serving(make_server(start=False), timeout=10) as c:
        assert [o.object_id for o in c.list_objects()] == [1, 2]


def test_the_client_command_sends_the_token_from_a_file(make_server, tmp_path, capsys):
    server = make_server(auth_token=TOKEN)
    (tmp_path / "token").write_text(f"  {TOKEN}\n")
    target = ["--target", f"127.0.0.1:{server.port}"]
    assert client_cli.main(target + ["--auth-token-file", str(tmp_path / "token"), "objects"]) == 0
    assert '"name": "box"' in capsys.readouterr().out
    assert client_cli.main(target + ["objects"]) == 1
    assert "UNAUTHENTICATED" in capsys.readouterr().err


@pytest.mark.parametrize("settings, message", [
    ({"auth_token": TOKEN, "auth_token_file": "t"}, "exclude each other"),
    ({"auth_token_file": "/nonexistent/token"}, "auth_token_file: cannot read /nonexistent/token"),
    ({"auth_token_file": "EMPTY"}, "the token is empty"),
    ({"auth_token": "two words"}, "printable ASCII without spaces"),
])
def test_a_bad_token_setting_stops_start_up(base_config, tmp_path, settings, message):
    (tmp_path / "empty").write_text("\n")
    settings = {k: str(tmp_path / "empty") if v == "EMPTY" else v for k, v in settings.items()}
    with pytest.raises(ConfigError, match=message):
        app.PoseServer(ServerConfig(**{**base_config.__dict__, **settings}))


def test_the_token_never_shows_in_the_config_repr():
    assert TOKEN not in repr(ServerConfig(auth_token=TOKEN))


# -- where the server listens ------------------------------------------------------------------
def _listening_addresses(port: int) -> set[ipaddress.IPv4Address]:
    """The local addresses of the TCP sockets listening on ``port``, IPv4-mapped IPv6 ones as IPv4."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            hex_address, hex_port = local.split(":")
            if state != "0A" or int(hex_port, 16) != port:
                continue
            # The kernel prints each 32-bit word of the address in host (little-endian) order.
            raw = b"".join(bytes.fromhex(hex_address[i:i + 8])[::-1] for i in range(0, len(hex_address), 8))
            address = ipaddress.ip_address(raw)
            found.add(address.ipv4_mapped or address if address.version == 6 else address)
    return found


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp6"), reason="reads Linux's /proc/net/tcp")
def test_by_default_the_server_and_its_metrics_listen_on_loopback_only(make_server):
    assert ServerConfig().host == ServerConfig().metrics_host == "127.0.0.1"
    server = make_server()  # host and metrics_host left at their defaults
    loopback = {ipaddress.ip_address("127.0.0.1")}  # not 0.0.0.0 or ::
    assert _listening_addresses(server.port) == loopback
    assert _listening_addresses(server.metrics_port) == loopback


# -- checkpoints -------------------------------------------------------------------------------
class _Payload:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


@pytest.mark.parametrize("name", ["model.pt", "model.ckpt", "model.safetensors"])
def test_a_pickle_checkpoint_is_refused_at_start_up_without_being_run(name, checkpoint, objects_dir, tmp_path,
                                                                      capsys, monkeypatch):
    marker = tmp_path / "marker"
    path = tmp_path / name
    path.write_bytes(pickle.dumps(_Payload(marker)))
    path.with_suffix(".json").write_text(checkpoint.with_suffix(".json").read_text())
    monkeypatch.setattr(app.PoseServer, "start", lambda self: self.shutdown_requested.set())
    parser = argparse.ArgumentParser()
    app.add_arguments(parser)
    code = app.run(parser.parse_args(["--checkpoint", str(path), "--objects", str(objects_dir), "--port", "0",
                                      "--metrics-port", "-1"]))
    err = capsys.readouterr().err
    assert code == 2
    assert ("pickle files are refused" if name != "model.safetensors" else "not a safetensors file") in err
    assert not marker.exists()


# -- message size caps -------------------------------------------------------------------------
def test_responses_over_the_send_cap_are_not_sent(make_server):
    server = make_server(max_send_message_bytes=1500)  # about 10 hypotheses and their modes
    stub = pb_grpc.PoseEstimatorStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    small = frame_to_proto(frame_of(render(server)))
    small.params.particles = 2
    assert stub.EstimatePose(small, timeout=30).results[0].status.code == 0
    large = frame_to_proto(frame_of(render(server)))
    large.params.particles = 64
    with pytest.raises(grpc.RpcError) as e:
        stub.EstimatePose(large, timeout=30)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stub.EstimatePose(small, timeout=30).results[0].status.code == 0


# -- the filesystem ----------------------------------------------------------------------------
def _string_fields(descriptor, prefix: str = "") -> set[str]:
    found = set()
    for f in descriptor.fields:
        if f.type == f.TYPE_STRING:
            found.add(prefix + f.name)
        elif f.type == f.TYPE_MESSAGE and f.message_type.full_name.startswith("particlepose."):
            found |= _string_fields(f.message_type, f"{prefix}{f.name}.")
    return found


def test_no_request_field_can_name_a_path():
    """The only text a client sends is the request id, which is only echoed. A new string field
    (a path, a URL, a model name) must come with its own review: this test will fail."""
    service = pb.DESCRIPTOR.services_by_name["PoseEstimator"]
    strings = {m.name: _string_fields(m.input_type) for m in service.methods}
    assert strings == {"EstimatePose": {"request_id"}, "StreamEstimatePose": {"frame.request_id"},
                       "ListObjects": set(), "GetServerInfo": set()}


_opened: list[tuple[str, tuple]] = []
_recording = threading.Event()


def _audit(event: str, args: tuple) -> None:
    if _recording.is_set() and event.startswith(("open", "os.", "shutil.", "subprocess.", "pickle.")):
        if threading.current_thread().name.startswith(("rpc", "batcher")):
            _opened.append((event, args))


def test_serving_a_request_touches_no_file(server):
    """Through the audit hooks of the interpreter: the RPC and batcher threads open, list, run
    or unpickle nothing while they serve requests full of path-like text."""
    sys.addaudithook(_audit)  # hooks cannot be removed; it records only while the event is set
    stub = pb_grpc.PoseEstimatorStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    request = frame_to_proto(frame_of(render(server), request_id="../../../../etc/passwd"))
    request.objects.add(object_id=1, instance=1).mask.png = b"/etc/shadow"
    stub.EstimatePose(request, timeout=30)  # once before, so that lazy imports are not counted
    _recording.set()
    try:
        response = stub.EstimatePose(request, timeout=30)
        list(stub.StreamEstimatePose(iter([pb.StreamEstimatePoseRequest(frame=request)]), timeout=30))
    finally:
        _recording.clear()
    assert response.request_id == "../../../../etc/passwd" and response.results[0].status.code == 0
    assert "not a readable PNG" in response.results[1].status.message
    assert _opened == []
