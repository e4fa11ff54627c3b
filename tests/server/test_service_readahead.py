"""A stream's frames prepared one ahead (server.readahead): order, errors, the overlap itself, and
a client that sends each frame only after the answer to the one before."""
from __future__ import annotations

import queue
import threading
import time

import pytest

from client import TrackingOptions
from client.convert import frame_to_proto, tracking_to_proto
from client.stubs import pose_estimator_pb2 as pb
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


def test_the_reader_holds_at_most_one_message_beyond_the_one_being_handled():
    read = []

    def messages():
        for k in range(5):
            read.append(k)
            yield k

    stream = read_ahead(messages(), lambda m: m)
    assert next(stream).message == 0
    time.sleep(0.3)  # time enough for a reader that would run on
    assert read == [0, 1]
    assert next(stream).message == 1
    time.sleep(0.3)
    assert read == [0, 1, 2]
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
