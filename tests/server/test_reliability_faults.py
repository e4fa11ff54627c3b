"""Faults: a failing batch fails only its own requests; bad checkpoints and objects stop start-up
with the reason; SIGTERM drains what is in flight; a client that vanishes mid-stream gives its
resources back."""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import grpc
import pytest
import torch
from prometheus_client.parser import text_string_to_metric_families

from client import InferenceParams, PoseClient
from client.convert import frame_to_proto, tracking_to_proto
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from client.types import TrackingOptions
from model.network.checkpoint import save_checkpoint
from model.network.config import tiny
from model.data.objects import model_filename
from model.network.score_model import ScoreModel
from server import app
from server.objects import load_objects
from service_helpers import frame_of, raw_stub, render
from service_helpers import scrape, wait_for

REPO = Path(__file__).resolve().parents[2]
POISON = 666  # the seed whose batch the wrapped estimator fails


class FailingEstimator:
    """Wraps the server's ``estimate_batch``: records each batch's seeds, holds the first batch
    until ``release`` is set, and raises inside any batch that holds the poisoned seed."""

    def __init__(self, server):
        self._original = server.estimator.estimate_batch
        server.estimator.estimate_batch = self
        self.batches: list[list[int]] = []
        self.entered = threading.Event()
        self.release = threading.Event()

    def __call__(self, requests):
        seeds = [r.params.seed for r in requests]
        self.batches.append(seeds)
        self.entered.set()
        self.release.wait(30)
        if POISON in seeds:
            raise RuntimeError("CUDA error: an illegal memory access was encountered")
        return self._original(requests)


def test_an_exception_in_one_batch_fails_only_the_requests_in_that_batch(make_server):
    server = make_server(max_queue_delay_ms=0.0)
    fault = FailingEstimator(server)
    stub = raw_stub(server)
    view = render(server)

    def send(seed: int):
        return stub.EstimatePose.future(frame_to_proto(frame_of(view, params=InferenceParams(seed=seed))), timeout=30)

    before = send(1)
    assert fault.entered.wait(10)
    poisoned, neighbour = send(POISON), send(2)  # queued together behind the held batch
    wait_for(lambda: server.batcher.queued == 2)
    fault.release.set()
    assert before.result().results[0].status.code == 0
    for call in (poisoned, neighbour):
        with pytest.raises(grpc.RpcError) as e:
            call.result()
        assert e.value.code() == grpc.StatusCode.INTERNAL
        assert "inference failed: RuntimeError: CUDA error" in e.value.details()
    after = send(3).result()
    assert after.results[0].status.code == 0 and len(after.results[0].hypotheses) == 4
    # The two queued calls race to the server, so their order inside the shared batch varies.
    assert [sorted(b) for b in fault.batches] == [[1], sorted([POISON, 2]), [3]]
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as c:
        assert c.health() == "SERVING"
    assert scrape(server)[("particlepose_batch_failures_total", ())] == 1


# -- start-up ----------------------------------------------------------------------------------
def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    app.add_arguments(parser)
    return parser.parse_args(argv)


def _copy_checkpoint(checkpoint: Path, folder: Path, name: str, weights: bytes | None = None,
                     config: dict | None = None) -> Path:
    doc = json.loads(checkpoint.with_suffix(".json").read_text())
    if config is not None:
        doc["config"]["encoder"].update(config)
    (folder / f"{name}.json").write_text(json.dumps(doc))
    path = folder / f"{name}.safetensors"
    path.write_bytes(checkpoint.read_bytes() if weights is None else weights)
    return path


def _nan_checkpoint(folder: Path) -> Path:
    model = ScoreModel(tiny())
    with torch.no_grad():
        next(model.parameters())[0] = float("nan")
    return save_checkpoint(model, folder / "nan")


def _objects_with(objects_dir: Path, folder: Path, mesh: bytes | None) -> Path:
    """A copy of the test objects whose second mesh holds ``mesh`` (None: no such file)."""
    for f in objects_dir.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    target = folder / model_filename(2)
    if mesh is None:
        target.unlink()
    else:
        target.write_bytes(mesh)
    return folder


BAD_PLY = b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n"  # vertices without x, y, z
# case: (make (checkpoint, objects, tmp) -> (checkpoint, objects) to start with, what stderr must say)
BROKEN = {
    "truncated checkpoint": (lambda c, o, d: (_copy_checkpoint(c, d, "cut", c.read_bytes()[:1000]), o),
                             ["not a safetensors file"]),
    "checkpoint of random bytes": (lambda c, o, d: (_copy_checkpoint(c, d, "noise", os.urandom(4096)), o),
                                   ["not a safetensors file"]),
    "checkpoint of another config": (lambda c, o, d: (_copy_checkpoint(c, d, "other", config={"latent_vectors": 4}),
                                                      o), ["weights do not match the config"]),
    "checkpoint with NaN weights": (lambda c, o, d: (_nan_checkpoint(d), o), ["NaN or infinite weights"]),
    "unparsable mesh": (lambda c, o, d: (c, _objects_with(o, d, BAD_PLY)),
                        ["object 2 (", "obj_000002.ply) cannot be loaded: KeyError"]),
    "mesh that is not a PLY": (lambda c, o, d: (c, _objects_with(o, d, bytes(64))),
                               ["obj_000002.ply) cannot be loaded"]),
    "missing mesh": (lambda c, o, d: (c, _objects_with(o, d, None)), ["obj_000002.ply of object 2 is missing"]),
    "missing objects folder": (lambda c, o, d: (c, d / "nowhere"), ["nowhere is not a folder"]),
}


@pytest.mark.parametrize("case", list(BROKEN), ids=list(BROKEN))
def test_a_broken_checkpoint_or_object_stops_start_up_with_the_reason(case, checkpoint, objects_dir, tmp_path,
                                                                      capsys, monkeypatch):
    make, expected = BROKEN[case]
    weights, objects = make(checkpoint, objects_dir, tmp_path)
    # Were start-up to succeed, run() would serve until a signal: end it at once instead.
    monkeypatch.setattr(app.PoseServer, "start", lambda self: self.shutdown_requested.set())
    code = app.run(_parse(["--checkpoint", str(weights), "--objects", str(objects), "--port", "0",
                           "--metrics-port", "-1"]))
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("particlepose serve: ") and all(part in err for part in expected), err
    assert "Traceback" not in err


# -- shutdown ----------------------------------------------------------------------------------
def _metric(port: int, name: str) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return sum(s.value for f in text_string_to_metric_families(text) for s in f.samples if s.name == name)


def test_sigterm_drains_in_flight_requests_then_exits_0(tmp_path, checkpoint, objects_dir):
    config = tmp_path / "serve.toml"
    # One request per batch, ~1 s each on a busy core: the last one is still queued when
    # SIGTERM lands.
    config.write_text(f'checkpoint = "{checkpoint}"\nobjects = "{objects_dir}"\nport = 0\nmetrics_port = 0\n'
                      'default_particles = 4\ndefault_steps = 3\nmax_batch_particles = 4\nmax_particles = 4\n'
                      'max_queue_delay_ms = 0\ntorch_threads = 1\ngrace_s = 60\n')
    process = subprocess.Popen([sys.executable, "-m", "server", "--config", str(config)],
                               cwd=REPO, stderr=subprocess.PIPE, text=True)
    lines: list[dict] = []
    try:
        for line in process.stderr:
            lines.append(json.loads(line))
            if lines[-1]["msg"] == "serving":
                break
        listening = next(entry for entry in lines if entry["msg"] == "listening")
        drain = threading.Thread(target=lambda: lines.extend(json.loads(line) for line in process.stderr))
        drain.start()
        view = render(load_objects(objects_dir, 256))
        with grpc.insecure_channel(f"127.0.0.1:{listening['port']}") as channel:
            stub = pb_grpc.PoseEstimatorStub(channel)
            calls = [stub.EstimatePose.future(frame_to_proto(frame_of(
                view, params=InferenceParams(particles=4, steps=150, seed=i), request_id=f"r{i}")), timeout=120)
                for i in range(3)]
            wait_for(lambda: _metric(listening["metrics_port"], "particlepose_requests_total") == 3, timeout=60)
            process.send_signal(signal.SIGTERM)
            responses = [call.result() for call in calls]
        assert [r.request_id for r in responses] == ["r0", "r1", "r2"]
        assert all(r.results[0].status.code == 0 and len(r.results[0].hypotheses) == 4 for r in responses)
        assert process.wait(timeout=60) == 0
        drain.join(10)
    finally:
        if process.poll() is None:
            process.kill()
    messages = [(entry["msg"], entry.get("request_id")) for entry in lines]
    # The shutdown began while the last request was still waiting or running.
    assert messages.index(("stopping", None)) < messages.index(("frame", "r2"))
    assert messages[-1] == ("stopped", None)


def test_a_client_that_disconnects_mid_stream_frees_its_stream_and_tracks(make_server):
    server = make_server(workers=1)  # one RPC at a time: the stream's slot must come back
    view = render(server)
    options = tracking_to_proto(TrackingOptions())
    hold = threading.Event()

    def frames():
        for i in range(2):
            yield pb.StreamEstimatePoseRequest(frame=frame_to_proto(frame_of(view, request_id=f"f{i}")),
                                               tracking=options)
        hold.wait(30)  # the stream stays open, the client says nothing more

    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    responses = pb_grpc.PoseEstimatorStub(channel).StreamEstimatePose(frames(), timeout=60)
    assert [next(responses).results[0].tracking for _ in range(2)] == [pb.TRACKING_STATE_INITIALISED,
                                                                       pb.TRACKING_STATE_TRACKED]
    metrics = scrape(server)
    assert metrics[("particlepose_active_streams", ())] == 1 and metrics[("particlepose_active_tracks", ())] == 1
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as c:
        with pytest.raises(Exception, match="RESOURCE_EXHAUSTED"):
            c.list_objects()  # the stream holds the only RPC slot
        channel.close()  # gone without closing its side of the stream
        hold.set()
        wait_for(lambda: scrape(server)[("particlepose_active_streams", ())] == 0)
        assert scrape(server)[("particlepose_active_tracks", ())] == 0
        assert [o.object_id for o in c.list_objects()] == [1, 2]
        assert c.estimate(frame_of(view)).ok
