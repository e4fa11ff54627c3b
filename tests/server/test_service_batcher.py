"""The batcher on its own, with a fake model: batch formation, limits, cancellation, failures."""
from __future__ import annotations

import threading
import time
from concurrent.futures import CancelledError
from dataclasses import dataclass

import pytest

from server.batcher import BatchFailed, Batcher, BatcherConfig, Closed, Expired, QueueFull, WorkItem


@dataclass(frozen=True)
class FakeJob:
    particles: int
    value: int = 0


class FakeModel:
    """Records each batch; ``gate`` (when set) holds the worker inside a batch until released."""

    def __init__(self, fail_on: int | None = None):
        self.batches: list[list[int]] = []
        self.fail_on = fail_on
        self.gate: threading.Event | None = None
        self.entered = threading.Event()

    def __call__(self, jobs: list[FakeJob]) -> list[int]:
        self.batches.append([j.value for j in jobs])
        self.entered.set()
        if self.gate is not None:
            self.gate.wait(10)
        if self.fail_on in (j.value for j in jobs):
            raise RuntimeError("boom")
        return [j.value * 10 for j in jobs]


def make(model: FakeModel, **config) -> Batcher:
    batcher = Batcher(model, BatcherConfig(**config))
    batcher.start()
    return batcher


def held(**config) -> tuple[FakeModel, Batcher, object]:
    """A batcher whose model is held inside a first batch (job value 0): ``(model, batcher, its future)``."""
    model = FakeModel()
    model.gate = threading.Event()
    batcher = make(model, max_queue_delay_s=0.0, **config)
    running = batcher.submit(WorkItem([FakeJob(config.get("max_batch_particles", 4), 0)]))
    assert model.entered.wait(5)
    return model, batcher, running


def test_items_that_arrive_within_the_delay_share_a_batch():
    model = FakeModel()
    batcher = make(model, max_batch_particles=100, max_queue_delay_s=0.3)
    futures = [batcher.submit(WorkItem([FakeJob(4, i), FakeJob(4, i + 100)])) for i in range(3)]
    outputs = [f.result(5) for f in futures]
    batcher.close()
    assert model.batches == [[0, 100, 1, 101, 2, 102]]
    assert [o.results for o in outputs] == [[0, 1000], [10, 1010], [20, 1020]]
    assert all(o.stats.requests == 3 and o.stats.particles == 24 for o in outputs)


def test_a_full_batch_runs_without_waiting_for_the_delay():
    model = FakeModel()
    batcher = make(model, max_batch_particles=8, max_queue_delay_s=30.0)
    start = time.monotonic()
    futures = [batcher.submit(WorkItem([FakeJob(4, i)])) for i in range(2)]
    for f in futures:
        f.result(5)
    assert time.monotonic() - start < 5
    assert model.batches == [[0, 1]]
    batcher.close()


def test_items_beyond_the_particle_limit_wait_for_the_next_batch():
    model = FakeModel()
    model.gate = threading.Event()
    batcher = make(model, max_batch_particles=8, max_queue_delay_s=0.2)
    first = batcher.submit(WorkItem([FakeJob(8, 10)]))
    assert model.entered.wait(5)
    rest = [batcher.submit(WorkItem([FakeJob(4, v)])) for v in (11, 12, 13)]
    model.gate.set()
    for f in [first, *rest]:
        f.result(5)
    batcher.close()
    assert model.batches == [[10], [11, 12], [13]]


def test_a_full_queue_refuses_new_items():
    model, batcher, running = held(max_batch_particles=4, max_queue_size=2)
    queued = [batcher.submit(WorkItem([FakeJob(4, i)])) for i in (1, 2)]
    with pytest.raises(QueueFull):
        batcher.submit(WorkItem([FakeJob(4, 3)]))
    model.gate.set()
    for f in [running, *queued]:
        f.result(5)
    batcher.close()


def test_cancelled_and_expired_items_leave_the_queue_unrun():
    model, batcher, running = held(max_batch_particles=4, max_queue_size=3)
    cancelled = WorkItem([FakeJob(4, 1)])
    expired = WorkItem([FakeJob(4, 2)], deadline=time.monotonic() + 0.05)
    kept = WorkItem([FakeJob(4, 3)])
    for item in (cancelled, expired, kept):
        batcher.submit(item)
    batcher.cancel(cancelled)
    assert batcher.queued == 2  # out of the queue at once, freeing its place
    time.sleep(0.1)
    model.gate.set()
    running.result(5)
    assert kept.future.result(5).results == [30]
    with pytest.raises(CancelledError):
        cancelled.future.result(0)
    with pytest.raises(Expired):
        expired.future.result(0)
    batcher.close()
    assert model.batches == [[0], [3]]


def test_an_exception_fails_only_its_batch_and_the_worker_goes_on():
    model = FakeModel(fail_on=1)
    batcher = make(model, max_batch_particles=4, max_queue_delay_s=0.0)
    with pytest.raises(BatchFailed, match="RuntimeError: boom"):
        batcher.submit(WorkItem([FakeJob(4, 1)])).result(5)
    assert batcher.submit(WorkItem([FakeJob(4, 2)])).result(5).results == [20]
    batcher.close()


def test_close_works_off_the_queue_then_refuses():
    model, batcher, running = held(max_batch_particles=4)
    futures = [running] + [batcher.submit(WorkItem([FakeJob(4, i)])) for i in (1, 2)]
    closer = threading.Thread(target=batcher.close)
    closer.start()
    model.gate.set()
    closer.join(5)
    assert [f.result(0).results for f in futures] == [[0], [10], [20]]
    with pytest.raises(Closed):
        batcher.submit(WorkItem([FakeJob(4, 9)]))


def test_warmup_runs_on_the_worker_and_reports_its_outcome():
    seen: list = []
    threads: list = []
    batcher = Batcher(FakeModel(), BatcherConfig())
    done = threading.Event()
    batcher.start(warmup=lambda: threads.append(threading.current_thread().name) or 1 / 0,
                  on_ready=lambda error: (seen.append(error), done.set()))
    assert done.wait(5)
    batcher.close()
    assert threads == ["batcher"]
    assert isinstance(seen[0], ZeroDivisionError)


def test_an_item_larger_than_a_batch_is_refused():
    batcher = Batcher(FakeModel(), BatcherConfig(max_batch_particles=4))
    with pytest.raises(ValueError, match="exceed the batch size"):
        batcher.submit(WorkItem([FakeJob(3), FakeJob(3)]))
