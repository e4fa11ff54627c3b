"""A stream's frames prepared one ahead (server.readahead): order, errors, the overlap itself, and
a client that sends each frame only after the answer to the one before."""
from __future__ import annotations

import queue
import threading
import types

import pytest

from client import TrackingOptions
from client.convert import frame_to_proto, tracking_to_proto
from client.stubs import pose_estimator_pb2 as pb
from server import readahead
from server.readahead import read_ahead
from service_helpers import frame_of, raw_stub, render


def test_messages_come_in_order_each_prepared_once_and_a_failed_one_carries_its_error():
    prepared = []

    def prepare(m: int) -> int:
        prepared.append(m)
        if m == 2:
            raise ValueError("bad frame 2")
        return m * 10

    arrivals = list(read_ahead(iter(range(4)), prepare))
    assert [a.message for a in arrivals] == [0, 1, 2, 3] and prepared == [0, 1, 2, 3]
    assert [a.frame() for a in arrivals if a.message != 2] == [0, 10, 30]
    with pytest.raises(ValueError, match="bad frame 2"):
        arrivals[2].frame()
    assert all(a.prepare_s >= 0 for a in arrivals)


def test_the_next_message_is_prepared_while_the_one_before_is_being_handled():
    second = threading.Event()

    def prepare(m: int) -> int:
        if m == 1:
            second.set()
        return m

    stream = read_ahead(iter(range(3)), prepare)
    next(stream)
    # The consumer still holds message 0: message 1 is prepared all the same.
    assert second.wait(5)
    assert [a.message for a in stream] == [1, 2]


class WatchedSlots(threading.Semaphore):
    """The reader's slots, recording how many messages the reader had read each time its wait for a
    slot runs out: such a refusal is the reader's own sign that it is holding back."""

    def __init__(self, value: int, read: list):
        super().__init__(value)
        self.read = read
        self.refusals: queue.Queue = queue.Queue()

    def acquire(self, blocking: bool = True, timeout: float | None = None) -> bool:
        got = super().acquire(blocking, timeout)
        if not got:
            self.refusals.put(len(self.read))
        return got

    def read_when_refused(self, at_least: int) -> int:
        """How many messages the reader had read when first refused a slot with ``at_least`` of them
        read; the refusals before that one were waits for the consumer to take a message."""
        try:
            while (count := self.refusals.get(timeout=30)) < at_least:
                pass
        except queue.Empty:
            raise AssertionError(f"the reader never waited for a slot, having read {self.read}") from None
        return count


def test_the_reader_holds_at_most_one_message_beyond_the_one_being_handled(monkeypatch):
    read = []
    slots: list[WatchedSlots] = []

    def watched(value: int) -> WatchedSlots:
        slots.append(WatchedSlots(value, read))
        return slots[-1]

    # server.readahead's own view of threading, so that no other code's semaphores are watched
    monkeypatch.setattr(readahead, "threading", types.SimpleNamespace(**{**vars(threading), "Semaphore": watched}))

    def messages():
        for k in range(5):
            read.append(k)
            yield k

    stream = read_ahead(messages(), lambda m: m)
    assert next(stream).message == 0
    # A reader that would run on is refused no slot before reading a third message, if ever.
    assert slots[0].read_when_refused(2) == 2 and read == [0, 1]
    assert next(stream).message == 1
    assert slots[0].read_when_refused(3) == 3 and read == [0, 1, 2]
    assert [a.message for a in stream] == [2, 3, 4]


class Fatal(BaseException):
    """Not an Exception: what no frame's answer can carry."""


def test_a_reader_ended_by_what_no_frame_answers_ends_the_stream_instead_of_hanging_it():
    def prepare(m: int) -> int:
        if m == 1:
            raise Fatal()
        return m

    stream = read_ahead(iter(range(3)), prepare)
    assert next(stream).message == 0
    with pytest.raises(Fatal):
        next(stream)


def test_an_error_of_the_stream_itself_comes_after_the_messages_before_it():
    def messages():
        yield 0
        yield 1
        raise RuntimeError("the call was cancelled")

    stream = read_ahead(messages(), lambda m: m)
    assert [next(stream).message, next(stream).message] == [0, 1]
    with pytest.raises(RuntimeError, match="cancelled"):
        next(stream)


def test_closing_the_stream_stops_its_reader():
    def endless():
        k = 0
        while True:
            yield k
            k += 1

    before = threading.active_count()
    stream = read_ahead(endless(), lambda m: m)
    assert next(stream).message == 0
    stream.close()
    for thread in threading.enumerate():
        if thread.name == "read-ahead":
            thread.join(timeout=5)
    assert threading.active_count() <= before


def test_a_client_that_waits_for_each_answer_before_sending_the_next_frame_is_answered(server):
    # A robot loop: frame k + 1 is sent only once the answer to frame k is in. Reading ahead must
    # not wait for a frame that the client will only send after this answer.
    frames = [frame_to_proto(frame_of(render(server, shift=0.003 * k), request_id=f"f{k}")) for k in range(3)]
    outbox: queue.Queue = queue.Queue()

    def requests():
        while (message := outbox.get()) is not None:
            yield message

    outbox.put(pb.StreamEstimatePoseRequest(frame=frames[0], tracking=tracking_to_proto(TrackingOptions())))
    answers = []
    for response in raw_stub(server).StreamEstimatePose(requests(), timeout=60):
        answers.append(response)
        if len(answers) < len(frames):
            outbox.put(pb.StreamEstimatePoseRequest(frame=frames[len(answers)],
                                                    tracking=tracking_to_proto(TrackingOptions())))
        else:
            outbox.put(None)
    assert [a.request_id for a in answers] == ["f0", "f1", "f2"]
    assert [a.results[0].tracking for a in answers] == [pb.TRACKING_STATE_INITIALISED, pb.TRACKING_STATE_TRACKED,
                                                         pb.TRACKING_STATE_TRACKED]
