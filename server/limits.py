"""The ``workers`` limit on PoseEstimator RPCs in progress, as a gRPC server interceptor.

A call beyond the limit is refused at once with RESOURCE_EXHAUSTED instead of waiting unseen in
the thread pool's queue. Health checks (``grpc.health.v1``) and reflection are not counted: a
server whose every slot is taken, say by ``workers`` open tracking streams, is busy, not dead,
and its liveness probe must still get an answer. (gRPC's own ``maximum_concurrent_rpcs`` counts
every method, health included, which is why the server does not use it.)

A unary call holds its slot while its handler runs; a stream holds it until it ends, however it
ends: completion, an error, the client cancelling or disconnecting, or the server stopping.
"""
from __future__ import annotations

import logging
import threading

import grpc

from server.auth import HANDLERS
from server.logs import event
from server.metrics import Metrics

log = logging.getLogger(__name__)
UNLIMITED_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


class InFlightLimitInterceptor(grpc.ServerInterceptor):
    """Counts the limited calls in progress (``in_flight``) and refuses those beyond ``limit``."""

    def __init__(self, limit: int, metrics: Metrics):
        self.limit = limit
        self._metrics = metrics
        self._lock = threading.Lock()
        self._in_flight = 0

    @property
    def in_flight(self) -> int:
        return self._in_flight

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        # An unknown method (None) is answered UNIMPLEMENTED by gRPC at once: nothing to hold.
        if handler is None or handler_call_details.method.startswith(UNLIMITED_PREFIXES):
            return handler
        name = handler_call_details.method.rsplit("/", 1)[-1]
        # The slot is taken inside the handler, on the pool thread, not here: a call that never
        # reaches its handler (cancelled while queued, a request too large to read) never takes
        # one and so cannot leak one.
        if handler.response_streaming:
            behaviour = handler.unary_stream or handler.stream_stream

            def limited(request_or_iterator, context):
                release = self._acquire(name, context)
                try:
                    yield from behaviour(request_or_iterator, context)
                finally:
                    release()
        else:
            behaviour = handler.unary_unary or handler.stream_unary

            def limited(request_or_iterator, context):
                release = self._acquire(name, context)
                try:
                    return behaviour(request_or_iterator, context)
                finally:
                    release()

        make = HANDLERS[(handler.request_streaming, handler.response_streaming)]
        return make(limited, request_deserializer=handler.request_deserializer,
                    response_serializer=handler.response_serializer)

    def _acquire(self, name: str, context: grpc.ServicerContext):
        """Take a slot and return its (idempotent) release, or abort the call RESOURCE_EXHAUSTED."""
        with self._lock:
            taken = self._in_flight
            if taken < self.limit:
                self._in_flight += 1
                self._metrics.rpcs_in_flight.inc()
        if taken >= self.limit:
            message = (f"the server is busy: RPCs in flight {taken}, limit {self.limit} (the `workers` setting); "
                       "retry later or on another replica")
            self._metrics.errors.labels(name, grpc.StatusCode.RESOURCE_EXHAUSTED.name).inc()
            event(log, logging.WARNING, "busy", method=name, in_flight=taken, workers=self.limit)
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, message)

        released = False

        def release() -> None:
            nonlocal released
            with self._lock:
                if released:
                    return
                released = True
                self._in_flight -= 1
                self._metrics.rpcs_in_flight.dec()

        # The handler's own ``finally`` gives the slot back before the status goes out, so a
        # client that saw its call end finds the slot free. The callback covers a stream gRPC
        # stops iterating while it waits at a ``yield`` (the client went away as a response was
        # being sent): its generator is only closed when collected.
        context.add_callback(release)
        return release

