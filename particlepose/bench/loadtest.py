"""``python -m particlepose.bench.loadtest``: a bounded load test over loopback, and the check that nothing is
lost under it.

``clients`` threads, each on its own channel, send ``requests`` frames each as fast as answers
come back: unary calls, and for ``stream_clients`` of them one stream of all their frames. Every
frame carries its own request id and a seed from a small set; before the load, each seed runs
once alone. Then every frame must get exactly one answer (a result, RESOURCE_EXHAUSTED or
DEADLINE_EXCEEDED), each echoed request id must be one that was sent and answered once, and each
result must equal the unloaded result of its seed. A fraction of the unary calls get a deadline
too short to be met, so that DEADLINE_EXCEEDED is exercised too. ``--rounds`` repeats the load:
the first round grows the process once (threads, allocator arenas, gRPC buffers); memory that
keeps growing round after round would be a leak.

    python -m particlepose.bench.loadtest --clients 8 --requests 25            # starts `python -m server`
    python -m particlepose.bench.loadtest --target 127.0.0.1:50051 --server-pid PID
    python -m particlepose.bench.loadtest --clients 8 --requests 25 -- --max-queue-size 4 --checkpoint FILE

Without ``--target`` it starts the server as a subprocess (the arguments after ``--`` go to it),
so that the memory figures are the server's own. Exit code 0 when nothing was lost, duplicated,
mismatched or answered with another code, else 1.
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np

from client import InferenceParams
from client.convert import frame_to_proto, status_code
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from model.data.pointcloud import CameraIntrinsics

from server.settings import DEFAULT_OBJECTS
from server.objects import load_objects
from particlepose.bench.frames import random_pose, render_view, view_frame

ALLOWED = ("OK", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED")
CAMERA = CameraIntrinsics(fx=572.4, fy=573.6, cx=325.3, cy=242.0, width=640, height=480)


@dataclass
class LoadReport:
    tried: int
    answers: Counter = field(default_factory=Counter)  # status code name -> answers
    lost: list[str] = field(default_factory=list)  # sent, never answered
    duplicated: list[str] = field(default_factory=list)  # answered more than once
    unexpected: list[str] = field(default_factory=list)  # an answer with a code outside ALLOWED or an unknown id
    mismatched: list[str] = field(default_factory=list)  # a result unlike the same seed's unloaded one
    rss_before_kib: int | None = None
    rss_after_kib: int | None = None
    seconds: float = 0.0  # the load itself, without the unloaded runs

    @property
    def ok(self) -> bool:
        return not (self.lost or self.duplicated or self.unexpected or self.mismatched)

    def lines(self) -> list[str]:
        codes = ", ".join(f"{code} {n}" for code, n in sorted(self.answers.items()))
        out = [f"requests tried: {self.tried} in {self.seconds:.1f} s",
               f"answers: {sum(self.answers.values())} ({codes})",
               f"lost: {len(self.lost)}, duplicated: {len(self.duplicated)}, other codes or unknown ids: "
               f"{len(self.unexpected)}", f"results unlike the unloaded result of their seed: {len(self.mismatched)}"]
        for name in ("lost", "duplicated", "unexpected", "mismatched"):
            if getattr(self, name):
                out.append(f"  {name}: {', '.join(getattr(self, name)[:8])}")
        if self.rss_before_kib is not None and self.rss_after_kib is not None:
            before, after = self.rss_before_kib / 1024, self.rss_after_kib / 1024
            out.append(f"server RSS: before {before:.1f} MiB, after {after:.1f} MiB ({after - before:+.1f} MiB)")
        return out


def rss_kib(pid: int | str = "self") -> int:
    """Resident set size of a process (Linux), in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/{pid}/status has no VmRSS")


def _poses(response: pb.EstimatePoseResponse) -> np.ndarray:
    """Every hypothesis of every object, ``(objects × hypotheses, 12)``: rotation then translation."""
    return np.array([list(h.pose.rotation) + list(h.pose.translation)
                     for r in response.results for h in r.hypotheses], dtype=np.float64)


def run_load(target: str, template: pb.EstimatePoseRequest, *, clients: int, requests: int, seeds: int = 4,
             stream_clients: int = 0, timeout_s: float = 120.0, short_deadline_every: int = 0,
             short_deadline_s: float = 0.002, metadata: tuple = (), atol: float = 1e-5,
             rss: Callable[[], int | None] = lambda: None) -> LoadReport:
    """Load ``target`` with copies of ``template`` (its params' seed replaced) and check the
    answers; ``rss()`` is read before and after the load."""

    def tagged(request_id: str, seed: int) -> pb.EstimatePoseRequest:
        request = pb.EstimatePoseRequest()
        request.CopyFrom(template)
        request.request_id = request_id
        request.params.seed = seed
        return request

    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.PoseEstimatorStub(channel)
        baseline = {seed: _poses(stub.EstimatePose(tagged(f"alone-{seed}", seed), timeout=timeout_s,
                                                   metadata=metadata))
                    for seed in range(seeds)}
    sent = {f"c{c}-{j}": tagged(f"c{c}-{j}", (c * requests + j) % seeds)
            for c in range(clients) for j in range(requests)}

    report = LoadReport(tried=len(sent), rss_before_kib=rss())
    answers: list[tuple[str, str, pb.EstimatePoseResponse | None]] = []  # (request id, code, response)
    lock = threading.Lock()

    def record(request_id: str, code: str, response: pb.EstimatePoseResponse | None) -> None:
        with lock:
            answers.append((request_id, code, response))

    def unary_client(client: int, stub: pb_grpc.PoseEstimatorStub) -> None:
        for j in range(requests):
            request = sent[f"c{client}-{j}"]
            short = short_deadline_every and j % short_deadline_every == short_deadline_every - 1
            try:
                response = stub.EstimatePose(request, timeout=short_deadline_s if short else timeout_s,
                                             metadata=metadata)
            except grpc.RpcError as e:
                record(request.request_id, e.code().name, None)
            else:
                record(response.request_id, "OK", response)

    def stream_client(client: int, stub: pb_grpc.PoseEstimatorStub) -> None:
        frames: Iterator[pb.StreamEstimatePoseRequest] = (
            pb.StreamEstimatePoseRequest(frame=sent[f"c{client}-{j}"]) for j in range(requests))
        try:
            # The deadline bounds the whole stream: each frame gets the time a unary call gets.
            for response in stub.StreamEstimatePose(frames, timeout=timeout_s * requests, metadata=metadata):
                record(response.request_id, status_code(response.status.code).name, response)
        except grpc.RpcError as e:  # the stream as a whole ended: its unanswered frames count as lost
            record(f"c{client}-stream", e.code().name, None)

    channels = [grpc.insecure_channel(target) for _ in range(clients)]
    threads = [threading.Thread(target=stream_client if c < stream_clients else unary_client,
                                args=(c, pb_grpc.PoseEstimatorStub(channels[c])), daemon=True)
               for c in range(clients)]
    start = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s * requests)
    report.seconds = time.monotonic() - start
    for ch in channels:
        ch.close()
    report.rss_after_kib = rss()

    seen: Counter = Counter()
    for request_id, code, response in answers:
        report.answers[code] += 1
        seen[request_id] += 1
        if code not in ALLOWED or request_id not in sent:
            report.unexpected.append(f"{request_id}: {code}")
        elif response is not None and code == "OK":
            seed = sent[request_id].params.seed
            poses, alone = _poses(response), baseline[seed]
            if response.params.seed != seed or poses.shape != alone.shape or not np.allclose(poses, alone, atol=atol,
                                                                                              rtol=0):
                report.mismatched.append(request_id)
    report.lost = [request_id for request_id in sent if seen[request_id] == 0]
    report.duplicated = [request_id for request_id, n in seen.items() if n > 1]
    return report


# -- command line ---------------------------------------------------------------------------------
def _start_server(server_args: list[str]) -> tuple[subprocess.Popen, int, list[str]]:
    """``python -m server`` on a free port; returns the process, its port and its log lines (kept
    being read, so that the server never blocks on a full pipe)."""
    process = subprocess.Popen([sys.executable, "-m", "server", "--port", "0", "--metrics-port", "-1",
                                "--log-level", "INFO", *server_args], stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    port = None
    for line in process.stderr:
        lines.append(line)
        entry = json.loads(line) if line.startswith("{") else {}
        port = entry.get("port", port) if entry.get("msg") == "listening" else port
        if entry.get("msg") == "serving":
            break
    else:
        raise SystemExit("loadtest: the server did not start:\n" + "".join(lines[-20:]))
    threading.Thread(target=lambda: lines.extend(process.stderr), daemon=True).start()
    return process, port, lines


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    server_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own_args = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(prog="python -m particlepose.bench.loadtest", description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=25, help="frames per client")
    parser.add_argument("--stream-clients", type=int, default=2, help="how many of the clients stream their frames")
    parser.add_argument("--seeds", type=int, default=4, help="distinct seeds, each also run alone first")
    parser.add_argument("--rounds", type=int, default=2, help="the load this many times, figures for each")
    parser.add_argument("--particles", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--short-deadline-every", type=int, default=10,
                        help="every n-th unary call of a client gets a 2 ms deadline (0: none)")
    parser.add_argument("--timeout", type=float, default=120.0, help="deadline of the other calls, seconds")
    parser.add_argument("--objects", default=str(DEFAULT_OBJECTS), help="BOP models folder to render a frame from")
    parser.add_argument("--object", type=int, help="object id to render (default: the folder's first)")
    parser.add_argument("--target", help="an already running server (default: start one)")
    parser.add_argument("--server-pid", type=int, help="with --target: the server's pid, for its memory figures")
    args = parser.parse_args(own_args)

    objects = load_objects(args.objects, 256)
    obj_id = args.object if args.object is not None else min(objects)
    view = render_view(objects[obj_id].model, *random_pose(np.random.default_rng(0)), CAMERA)
    template = frame_to_proto(view_frame(view, obj_id, CAMERA, InferenceParams(particles=args.particles,
                                                                               steps=args.steps)))
    process = None
    if args.target:
        target, pid = args.target, args.server_pid
    else:
        process, port, _ = _start_server(server_args)
        target, pid = f"127.0.0.1:{port}", process.pid
    print(f"load: {args.clients} clients ({args.stream_clients} streaming) × {args.requests} frames, "
          f"{args.particles} particles × {args.steps} steps, object {obj_id}, {target}", flush=True)
    reports = []
    try:
        for round_ in range(1, args.rounds + 1):
            reports.append(run_load(target, template, clients=args.clients, requests=args.requests, seeds=args.seeds,
                                    stream_clients=args.stream_clients, timeout_s=args.timeout,
                                    short_deadline_every=args.short_deadline_every,
                                    rss=(lambda: rss_kib(pid)) if pid else (lambda: None)))
            print(f"round {round_}:", *(f"  {line}" for line in reports[-1].lines()), sep="\n", flush=True)
    finally:
        if process is not None:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=120)
    if process is not None:
        print(f"server exit code after SIGTERM: {process.returncode}")
    return 0 if all(r.ok for r in reports) else 1


if __name__ == "__main__":
    sys.exit(main())
