"""Configuration, start-up failures, graceful shutdown, the ``serve`` process, and TLS."""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import grpc
import pytest

from client import PoseClient, PoseServiceError, TlsConfig
from client.stubs import pose_estimator_pb2 as pb
from server import app
from server.settings import ConfigError, ServerConfig, add_arguments, config_from_args, config_from_mapping
from server.objects import load_objects
from service_helpers import frame_of, render
from service_helpers import hold_model

REPO = Path(__file__).resolve().parents[2]


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(argv)


def test_config_file_then_flags(tmp_path):
    (tmp_path / "a.toml").write_text('port = 6001\nmax-queue-delay-ms = 2\nbf16 = true\n')
    (tmp_path / "a.json").write_text(json.dumps({"port": 6001, "max_queue_delay_ms": 2.0, "bf16": True}))
    from_toml = config_from_args(parse(["--config", str(tmp_path / "a.toml")]))
    assert from_toml == config_from_args(parse(["--config", str(tmp_path / "a.json")]))
    assert (from_toml.port, from_toml.max_queue_delay_ms, from_toml.bf16) == (6001, 2.0, True)
    overridden = config_from_args(parse(["--config", str(tmp_path / "a.toml"), "--port", "7000", "--no-bf16"]))
    assert (overridden.port, overridden.max_queue_delay_ms, overridden.bf16) == (7000, 2.0, False)
    assert config_from_args(parse([])) == ServerConfig()


@pytest.mark.parametrize("values, message", [
    ({"prot": 1}, "unknown key 'prot'"),
    ({"port": "50051"}, "port must be int"),
    ({"max_particles": 512}, "exceeds max_batch_particles"),
    ({"tls_cert": "c.pem"}, "tls_cert and tls_key go together"),
    ({"tracking_start_time": 0.0}, "tracking_start_time must be in (0, 1]"),
    ({"tracking_particles": 0}, "tracking_particles must be ≥ 1"),
    ({"tracking_scene_sample": -1}, "tracking_scene_sample must be ≥ 0 (0: the model's own), got -1"),
    ({"tracking_lost_fit_ratio": 0.0}, "tracking_lost_fit_ratio must be > 0 (inf: never lost), got 0.0"),
    ({"tracking_lost_score_ratio": float("nan")}, "tracking_lost_score_ratio must be > 0 (inf: never lost), got nan"),
])
def test_bad_settings_are_refused_with_the_reason(values, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        config_from_mapping(values)


def test_the_defaults_serve_the_bundled_objects_and_model():
    config = ServerConfig()
    assert Path(config.objects) == REPO / "assets" / "objects"
    assert Path(config.checkpoint) == REPO / "assets" / "model" / "default.safetensors"
    assert (config.host, config.port, config.device) == ("127.0.0.1", 50051, "auto")


def test_a_bundle_serves_its_own_objects_unless_objects_are_given(objects_dir):
    bundled = app.PoseServer(ServerConfig(model="generalist", port=0, metrics_port=-1))
    assert sorted(bundled.objects) == list(range(1, 11))
    mine = app.PoseServer(ServerConfig(model="generalist", objects=str(objects_dir), port=0, metrics_port=-1))
    assert Path(mine.config.objects) == objects_dir and sorted(mine.objects) != list(range(1, 11))
    assert Path(mine.config.checkpoint).parent.name == "generalist"


def test_a_missing_checkpoint_fails_at_once_with_a_clear_message(tmp_path, objects_dir, capsys):
    code = app.run(parse(["--checkpoint", str(tmp_path / "none.safetensors"), "--objects", str(objects_dir)]))
    assert code == 2
    err = capsys.readouterr().err
    assert "none.safetensors not found" in err and "--checkpoint" in err


def test_a_bad_objects_folder_fails_with_a_clear_message(tmp_path, checkpoint):
    with pytest.raises(ConfigError, match="models_info.json is missing"):
        app.PoseServer(ServerConfig(checkpoint=str(checkpoint), objects=str(tmp_path), port=0, metrics_port=-1))


def test_graceful_shutdown_finishes_in_flight_work_and_refuses_new_calls(make_server):
    server = make_server()
    gate, stub, _, in_flight = hold_model(server)
    stopper = threading.Thread(target=server.stop, kwargs={"grace": 20.0})
    stopper.start()
    while True:  # once stop has begun, new calls are refused
        try:
            stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=5)
        except grpc.RpcError as e:
            # A call that races the shutdown is cancelled; later ones find no server.
            assert e.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)
            break
    gate.release.set()
    response = in_flight.result(timeout=20)
    assert response.results[0].status.code == 0 and len(response.results[0].hypotheses) == 4
    stopper.join(20)
    assert not stopper.is_alive()


def test_serve_process_logs_json_serves_and_stops_on_sigterm(tmp_path, checkpoint, objects_dir):
    config = tmp_path / "serve.toml"
    config.write_text(f'checkpoint = "{checkpoint}"\nobjects = "{objects_dir}"\nport = 0\nmetrics_port = -1\n'
                      'default_particles = 4\ndefault_steps = 3\ntorch_threads = 1\n')
    process = subprocess.Popen([sys.executable, "-m", "server", "--config", str(config), "--grace-s", "2"],
                               cwd=REPO, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        for line in process.stderr:
            lines.append(json.loads(line))
            if lines[-1]["msg"] == "serving":
                break
        port = next(entry["port"] for entry in lines if entry["msg"] == "listening")
        with PoseClient(f"127.0.0.1:{port}", timeout=30) as c:
            assert c.estimate(frame_of(render(load_objects(objects_dir, 256)))).ok
        process.send_signal(signal.SIGTERM)
        _, rest = process.communicate(timeout=20)
        lines += [json.loads(line) for line in rest.splitlines()]
        assert process.returncode == 0
    finally:
        if process.poll() is None:
            process.kill()
    # Less the progress lines of the latent tables, which a warm-up logs where no earlier test built them.
    messages = [entry["msg"] for entry in lines if entry["logger"] != "model.inference.latent_cache"]
    assert messages[:2] == ["listening", "serving"] and messages[-2:] == ["stopping", "stopped"]
    frame = next(entry for entry in lines if entry["msg"] == "frame")
    assert frame["method"] == "EstimatePose" and frame["code"] == "OK" and frame["level"] == "INFO"


# -- TLS ---------------------------------------------------------------------------------------
def test_tls_serves_verified_clients_only(make_server, pki):
    server = make_server(tls_cert=str(pki["server"]), tls_key=str(pki["server_key"]))
    with PoseClient(f"127.0.0.1:{server.port}", tls=TlsConfig(ca=pki["ca"]), timeout=10) as c:
        assert c.health() == "SERVING" and c.estimate(frame_of(render(server))).ok
    with PoseClient(f"127.0.0.1:{server.port}", timeout=3) as plaintext:
        with pytest.raises(PoseServiceError) as e:
            plaintext.health()
        assert e.value.code == grpc.StatusCode.UNAVAILABLE


def test_mutual_tls_needs_a_client_certificate(make_server, pki):
    server = make_server(tls_cert=str(pki["server"]), tls_key=str(pki["server_key"]), tls_client_ca=str(pki["ca"]))
    with PoseClient(f"127.0.0.1:{server.port}", tls=TlsConfig(ca=pki["ca"]), timeout=3) as anonymous:
        with pytest.raises(PoseServiceError) as e:
            anonymous.health()
        assert e.value.code == grpc.StatusCode.UNAVAILABLE
    tls = TlsConfig(ca=pki["ca"], cert=pki["client"], key=pki["client_key"])
    with PoseClient(f"127.0.0.1:{server.port}", tls=tls, timeout=10) as c:
        assert c.health() == "SERVING"
