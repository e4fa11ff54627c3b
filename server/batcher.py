"""Dynamic batching: one worker thread owns the model and runs queued frames together.

Frames arrive as :class:`WorkItem` s (the jobs of one frame, i.e. its objects) into a bounded
FIFO queue. The worker takes the oldest item, then waits up to ``max_queue_delay`` after that
item's arrival for more, until the batch would exceed ``max_batch_particles``; then it runs all
the batch's jobs in one call, so particles of concurrent requests and of several objects share
device batches. Each item's future gets its own results back.

- A full queue refuses new items (:class:`QueueFull`), never drops queued ones.
- :meth:`Batcher.cancel` takes an item out of the queue at once (its RPC was cancelled or timed
  out); an item whose deadline passes while queued is dropped before its batch runs.
- An exception inside a batch fails that batch's items (:class:`BatchFailed`); the worker goes on.
- :meth:`Batcher.close` stops new items and returns once the queue has been worked off.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

from server.logs import event
from server.metrics import Metrics

log = logging.getLogger(__name__)


class SizedJob(Protocol):
    @property
    def particles(self) -> int: ...


J = TypeVar("J", bound=SizedJob)
R = TypeVar("R")


class QueueFull(Exception):
    """The queue holds ``max_queue_size`` items already."""


class Closed(Exception):
    """The batcher is shutting down and takes no new items."""


class Expired(Exception):
    """The item's deadline passed before its batch ran."""


class BatchFailed(Exception):
    """The batch's inference raised; the message says what."""


@dataclass(frozen=True)
class BatcherConfig:
    max_batch_particles: int = 256
    max_queue_delay_s: float = 0.005
    max_queue_size: int = 64


@dataclass(frozen=True)
class BatchStats:
    queue_s: float  # this item's wait, from submit to the start of its batch
    inference_s: float  # the whole batch's run
    requests: int  # items in the batch
    particles: int  # particles in the batch


@dataclass(frozen=True)
class BatchOutput(Generic[R]):
    results: list[R]  # one per job of the item, in order
    stats: BatchStats


@dataclass(eq=False)  # identity comparison: the queue removes exactly this item
class WorkItem(Generic[J, R]):
    jobs: Sequence[J]
    deadline: float | None = None  # time.monotonic() after which the result is useless
    future: Future = field(default_factory=Future)  # -> BatchOutput[R]
    enqueued: float = 0.0

    @property
    def particles(self) -> int:
        return sum(job.particles for job in self.jobs)


class Batcher(Generic[J, R]):
    """Args:
        run: the model call, ``jobs -> results`` (same length, same order); only ever called
            from the worker thread.
        config: batch and queue limits.
        metrics: batch sizes, queue and inference times, queue depth.
    """

    def __init__(self, run: Callable[[list[J]], list[R]], config: BatcherConfig, metrics: Metrics | None = None):
        self._run = run
        self.config = config
        self._metrics = metrics
        self._queue: deque[WorkItem[J, R]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        self.last_inference_s = 0.0  # how long the queue takes to move by one batch

    def start(self, warmup: Callable[[], object] | None = None,
              on_ready: Callable[[BaseException | None], None] | None = None) -> None:
        """Start the worker. It first calls ``warmup`` (from the worker thread, as the model is
        not thread-safe), then ``on_ready(None)``, or ``on_ready(error)`` if warm-up raised."""
        self._thread = threading.Thread(target=self._work, args=(warmup, on_ready), name="batcher", daemon=True)
        self._thread.start()

    def submit(self, item: WorkItem[J, R]) -> Future:
        """Queue ``item``; returns its future. Raises QueueFull, Closed, or ValueError for an item
        larger than one batch."""
        if item.particles > self.config.max_batch_particles:
            raise ValueError(f"{item.particles} particles exceed the batch size {self.config.max_batch_particles}")
        with self._cond:
            if self._closed:
                raise Closed("the server is shutting down")
            if len(self._queue) >= self.config.max_queue_size:
                raise QueueFull(f"{len(self._queue)} frames are waiting, the most the queue holds")
            item.enqueued = time.monotonic()
            self._queue.append(item)
            self._depth_changed()
            self._cond.notify_all()
        return item.future

    def cancel(self, item: WorkItem[J, R]) -> None:
        """Take ``item`` out of the queue and cancel its future; no effect once its batch runs."""
        with self._cond:
            try:
                self._queue.remove(item)
            except ValueError:
                pass
            else:
                self._depth_changed()
                self._cond.notify_all()  # the worker may be waiting on this item's delay
        item.future.cancel()

    def close(self, timeout: float | None = None) -> None:
        """Refuse new items, let the worker finish the queued ones, and wait for it."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def queued(self) -> int:
        with self._cond:
            return len(self._queue)

    # -- worker ---------------------------------------------------------------------------------
    def _work(self, warmup: Callable[[], object] | None, on_ready: Callable[[BaseException | None], None] | None) -> None:
        error: BaseException | None = None
        if warmup is not None:
            try:
                warmup()
            except Exception as e:  # reported through on_ready; the worker still serves the queue
                error = e
        if on_ready is not None:
            on_ready(error)
        while (batch := self._next_batch()) is not None:
            self._execute(batch)

    def _next_batch(self) -> list[WorkItem[J, R]] | None:
        limit = self.config.max_batch_particles
        with self._cond:
            while True:
                while not self._queue and not self._closed:
                    self._cond.wait()
                if not self._queue:
                    return None  # closed and worked off
                first = self._queue[0]
                close_at = first.enqueued + self.config.max_queue_delay_s
                # Wait for company while the oldest item is still queued and the batch not full.
                while not self._closed and self._queue and self._queue[0] is first:
                    if sum(item.particles for item in self._queue) >= limit:
                        break
                    remaining = close_at - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                batch = self._take(limit)
                self._depth_changed()
                if batch:
                    return batch

    def _take(self, limit: int) -> list[WorkItem[J, R]]:
        """Pop the oldest items that fit in one batch, dropping cancelled and expired ones."""
        batch: list[WorkItem[J, R]] = []
        total = 0
        now = time.monotonic()
        while self._queue:
            item = self._queue[0]
            if batch and total + item.particles > limit:
                break
            self._queue.popleft()
            if not item.future.set_running_or_notify_cancel():
                continue
            if item.deadline is not None and item.deadline <= now:
                item.future.set_exception(Expired("the deadline passed while the frame was queued"))
                continue
            batch.append(item)
            total += item.particles
        return batch

    def _execute(self, batch: list[WorkItem[J, R]]) -> None:
        start = time.monotonic()
        jobs = [job for item in batch for job in item.jobs]
        particles = sum(item.particles for item in batch)
        try:
            results = self._run(jobs)
        except Exception as e:
            log.exception("batch failed", extra={"fields": {"requests": len(batch), "particles": particles}})
            if self._metrics:
                self._metrics.batch_failures.inc()
            for item in batch:
                item.future.set_exception(BatchFailed(f"inference failed: {type(e).__name__}: {e}"))
            return
        inference_s = time.monotonic() - start
        self.last_inference_s = inference_s
        offset = 0
        for item in batch:
            stats = BatchStats(queue_s=start - item.enqueued, inference_s=inference_s,
                               requests=len(batch), particles=particles)
            item.future.set_result(BatchOutput(list(results[offset: offset + len(item.jobs)]), stats))
            offset += len(item.jobs)
            if self._metrics:
                self._metrics.queue_time.observe(stats.queue_s)
        if self._metrics:
            self._metrics.batch_particles.observe(particles)
            self._metrics.batch_requests.observe(len(batch))
            self._metrics.inference_time.observe(inference_s)
        event(log, logging.DEBUG, "batch", requests=len(batch), particles=particles,
              inference_ms=round(inference_s * 1e3, 3))

    def _depth_changed(self) -> None:
        if self._metrics:
            self._metrics.queue_depth.set(len(self._queue))
