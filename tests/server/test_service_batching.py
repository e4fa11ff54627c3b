"""Batching across concurrent clients, the bounded queue, deadlines, cancellation, failures, and
the Prometheus metrics that show them."""
from __future__ import annotations

import threading

import grpc
import pytest

from client import InferenceParams, PoseClient, PoseServiceError
from service_helpers import Gate, frame_of, hold_model, render, scrape, wait_for


def test_concurrent_clients_are_batched_together(make_server):
    clients = 4
    # A delay far past the calls' 30 s timeout: an answer at all means the batch closed because it
    # filled up (4 × 4 particles), never because the first frame waited its delay out.
    server = make_server(max_queue_delay_ms=3_600_000.0, max_batch_particles=4 * clients, max_particles=4)
    view = render(server)
    results = [None] * clients

    def call(i: int) -> None:
        with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
            results[i] = c.estimate(frame_of(view, params=InferenceParams(particles=4, steps=3, seed=i)))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert all(r is not None for r in results), "a call was not answered: the batch did not close when full"
    assert all(r.timing.batch_requests == clients and r.timing.batch_particles == 16 for r in results)
    m = scrape(server)
    assert m[("particlepose_batch_requests_count", ())] == 1
    assert m[("particlepose_batch_requests_sum", ())] == clients
    assert m[("particlepose_batch_requests_bucket", (("le", "3.0"),))] == 0  # no batch of fewer than 4
    assert m[("particlepose_batch_particles_sum", ())] == 16
    assert m[("particlepose_frames_total", (("method", "EstimatePose"),))] == clients
    assert m[("particlepose_queue_seconds_count", ())] == clients


def test_a_full_queue_answers_resource_exhausted_with_a_retry_delay(make_server):
    server = make_server(max_queue_size=1, max_queue_delay_ms=0.0)
    gate, stub, request, running = hold_model(server)
    queued = stub.EstimatePose.future(request, timeout=30)
    wait_for(lambda: server.batcher.queued == 1)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as c:
        with pytest.raises(PoseServiceError) as e:
            c.estimate(frame_of(render(server)))
    assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "queue" in e.value.message
    assert e.value.retry_delay is not None and e.value.retry_delay >= 0
    gate.release.set()
    assert running.result().results[0].status.code == 0 and queued.result().results[0].status.code == 0
    m = scrape(server)
    assert m[("particlepose_errors_total", (("code", "RESOURCE_EXHAUSTED"), ("method", "EstimatePose")))] == 1


def assert_the_dropped_one_never_ran(gate, stub, request, running) -> None:
    """Release the held batch; one worker takes the queue in order, so a frame sent now runs after
    anything left of a dropped one: only the held request and this one reach the model."""
    gate.release.set()
    running.result()
    stub.EstimatePose(request, timeout=30)
    assert gate.ran == [1, 1]


def test_a_request_past_its_deadline_leaves_the_queue_unrun(make_server):
    server = make_server(max_queue_delay_ms=0.0)
    gate, stub, request, running = hold_model(server)
    with pytest.raises(grpc.RpcError) as e:
        stub.EstimatePose(request, timeout=0.5)
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    wait_for(lambda: server.batcher.queued == 0)
    assert_the_dropped_one_never_ran(gate, stub, request, running)


def test_a_cancelled_request_leaves_the_queue(make_server):
    server = make_server(max_queue_delay_ms=0.0)
    gate, stub, request, running = hold_model(server)
    doomed = stub.EstimatePose.future(request, timeout=30)
    wait_for(lambda: server.batcher.queued == 1)
    doomed.cancel()
    wait_for(lambda: server.batcher.queued == 0)
    assert_the_dropped_one_never_ran(gate, stub, request, running)


def test_a_failing_batch_answers_internal_and_the_server_goes_on(make_server):
    server = make_server()
    gate = Gate(server, fail_once=True)
    gate.release.set()
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        with pytest.raises(PoseServiceError) as e:
            c.estimate(frame_of(render(server)))
        assert e.value.code == grpc.StatusCode.INTERNAL and "device lost" in e.value.message
        assert c.estimate(frame_of(render(server))).ok
    m = scrape(server)
    assert m[("particlepose_batch_failures_total", ())] == 1
    assert m[("particlepose_errors_total", (("code", "INTERNAL"), ("method", "EstimatePose")))] == 1


def test_metrics_count_requests_errors_and_latency(make_server):
    server = make_server()
    view = render(server)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        c.estimate(frame_of(view))
        with pytest.raises(PoseServiceError):
            c.estimate(frame_of(view, params=InferenceParams(particles=100_000)))
        list(c.stream([frame_of(view), frame_of(view)]))
        c.list_objects()
    m = scrape(server)
    assert m[("particlepose_requests_total", (("method", "EstimatePose"),))] == 2
    assert m[("particlepose_requests_total", (("method", "StreamEstimatePose"),))] == 1
    assert m[("particlepose_requests_total", (("method", "ListObjects"),))] == 1
    assert m[("particlepose_frames_total", (("method", "StreamEstimatePose"),))] == 2
    assert m[("particlepose_errors_total", (("code", "INVALID_ARGUMENT"), ("method", "EstimatePose")))] == 1
    assert m[("particlepose_frame_latency_seconds_count", (("method", "EstimatePose"),))] == 2
    assert m[("particlepose_frame_latency_seconds_count", (("method", "StreamEstimatePose"),))] == 2
    assert m[("particlepose_batch_inference_seconds_count", ())] == 3
