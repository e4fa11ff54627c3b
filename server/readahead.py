"""A stream's next frame decoded while the one before it is estimated.

A stream's frames depend on each other only through their jobs: a warm start needs the previous
frame's poses, but decoding, the checks and the mask cleaning of a frame need nothing of it. So a
thread of the stream's own reads each message as it arrives and prepares it at once, and the
stream's loop finds the frame decoded when it is done with the one before. On 2 CPU cores the
preparation (some 9 ms an object on the real YCB-V frames, most of it the mask cleaning) then runs
beside the engine instead of before it. The reader reads at most ``ahead`` messages beyond the one
the loop holds, so a client that sends faster than the server estimates is held back by the
stream's flow control, as before, and a stream holds at most ``ahead + 1`` decoded frames.
"""
from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

Message = TypeVar("Message")
Prepared = TypeVar("Prepared")

_END = object()
_POLL_S = 0.1  # how often a reader waiting for a slot looks whether the stream is still consumed


@dataclass(frozen=True)
class Arrival(Generic[Message, Prepared]):
    """One message of the stream, what preparing it gave (``prepared``, or the exception it raised
    in ``error``) and how long that took."""

    message: Message
    prepare_s: float
    prepared: Prepared | None = None
    error: Exception | None = None

    def frame(self) -> Prepared:
        """The prepared frame; raises what preparing it raised."""
        if self.error is not None:
            raise self.error
        return self.prepared  # type: ignore[return-value]


def read_ahead(messages: Iterator[Message], prepare: Callable[[Message], Prepared],
               ahead: int = 1) -> Iterator[Arrival[Message, Prepared]]:
    """``messages`` in order, each with ``prepare(message)`` run on a thread of its own as soon as
    it arrives. An exception that ``prepare`` raises travels with its message; anything else that
    ends the reader (the iterator's own exception: the call cancelled) is raised here after the
    messages before it. Closing this generator stops the reader at its next wait."""
    ready: queue.Queue = queue.Queue()
    slots = threading.Semaphore(ahead)  # messages the reader may hold beyond the loop's
    stop = threading.Event()

    def read() -> None:
        source = iter(messages)
        try:
            while True:
                while not slots.acquire(timeout=_POLL_S):
                    if stop.is_set():
                        return
                if stop.is_set():
                    return
                try:
                    message = next(source)
                except StopIteration:
                    ready.put(_END)
                    return
                received = time.monotonic()
                try:
                    prepared = prepare(message)
                    ready.put(Arrival(message, time.monotonic() - received, prepared=prepared))
                except Exception as e:  # the stream's loop answers it, as it would have inline
                    ready.put(Arrival(message, time.monotonic() - received, error=e))
        except BaseException as e:  # the iterator's own, or one no frame answers: the stream ends
            ready.put(e)

    threading.Thread(target=read, name="read-ahead", daemon=True).start()
    try:
        while True:
            item = ready.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            slots.release()  # done with the message before: the reader may read the next
            yield item
    finally:
        stop.set()
