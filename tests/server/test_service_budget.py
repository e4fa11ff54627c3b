"""The time budget of one frame (ServerLimits.frame_budget_ms), over a real socket: a frame whose
particles and steps would take longer than it is refused with RESOURCE_EXHAUSTED before any work,
while another client's stream goes on."""
from __future__ import annotations

import threading

import grpc
import pytest

from client import InferenceParams, PoseClient, PoseServiceError
from service_helpers import frame_of, render

BUDGET_MS = 2000.0


def test_the_cost_of_a_particle_step_is_measured_at_start_up_and_the_budget_listed(make_server):
    server = make_server(frame_budget_ms=BUDGET_MS)
    assert server.budget.ms_per_particle_step > 0
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        assert client.server_info().limits.frame_budget_ms == BUDGET_MS


def test_a_heavy_frame_is_refused_before_any_work_while_a_light_client_s_stream_goes_on(make_server, monkeypatch):
    budget_ms = 200.0
    server = make_server(frame_budget_ms=budget_ms)
    view = render(server)
    # Steps that the measured cost puts at five times the budget, within max_steps.
    heavy_steps = int(5 * budget_ms / (server.config.default_particles * server.budget.ms_per_particle_step)) + 1
    assert heavy_steps <= server.config.max_steps, "the test model runs too slowly for this test"
    heavy = frame_of(view, params=InferenceParams(steps=heavy_steps, seed=1))
    light = [frame_of(view, params=InferenceParams(seed=i)) for i in range(6)]
    ran = []
    run = server.estimator.estimate_batch
    monkeypatch.setattr(server.estimator, "estimate_batch", lambda requests: ran.append(requests) or run(requests))
    refusals: list[PoseServiceError] = []
    done = threading.Event()

    def heavy_client() -> None:
        with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
            while not done.is_set():
                with pytest.raises(PoseServiceError) as refused:
                    client.estimate(heavy)
                refusals.append(refused.value)

    thread = threading.Thread(target=heavy_client)
    thread.start()
    try:
        with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
            results = list(client.stream(light))
    finally:
        done.set()
        thread.join(30)
    assert refusals and all(r.code == grpc.StatusCode.RESOURCE_EXHAUSTED for r in refusals)
    assert "frame_budget_ms" in refusals[0].message and "params.steps" in refusals[0].message
    assert [v.field for v in refusals[0].violations] == ["params.steps"]
    assert len(results) == len(light) and all(o.ok for r in results for o in r.objects)
    # The estimator only ever saw the light frames: a refusal cost no inference.
    assert all(r.params.steps == server.config.full_search_steps for batch in ran for r in batch)


def test_without_a_budget_nothing_is_refused_for_its_cost(make_server):
    server = make_server(frame_budget_ms=0.0)
    assert server.budget is None
    with PoseClient(f"127.0.0.1:{server.port}", timeout=60) as client:
        assert client.server_info().limits.frame_budget_ms == 0.0
        assert client.estimate(frame_of(render(server), params=InferenceParams(steps=40, seed=1))).objects[0].ok


def test_a_frame_within_the_server_s_defaults_is_never_refused_for_its_cost(make_server):
    server = make_server(frame_budget_ms=1e-6)  # a budget no frame meets
    view = render(server)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        assert client.estimate(frame_of(view)).objects[0].ok
        with pytest.raises(PoseServiceError) as refused:
            client.estimate(frame_of(view, params=InferenceParams(steps=server.config.full_search_steps + 1, seed=1)))
    assert refused.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
