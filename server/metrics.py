"""Prometheus metrics of one server, in a registry of its own (so several servers can live in
one process, as in the tests), served over HTTP by ``prometheus_client``."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
_PARTICLE_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
_REQUEST_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("particlepose_requests", "RPCs received", ["method"], registry=r)
        self.frames = Counter("particlepose_frames", "frames received (one per unary call, many per stream)",
                              ["method"], registry=r)
        self.errors = Counter("particlepose_errors", "RPCs and stream frames that ended with a non-OK status",
                              ["method", "code"], registry=r)
        self.object_errors = Counter("particlepose_object_errors", "object results with a non-OK status",
                                     ["code"], registry=r)
        self.latency = Histogram("particlepose_frame_latency_seconds", "from receiving a frame to its response",
                                 ["method"], buckets=_LATENCY_BUCKETS, registry=r)
        self.queue_time = Histogram("particlepose_queue_seconds", "time a frame waited for its batch",
                                    buckets=_LATENCY_BUCKETS, registry=r)
        self.inference_time = Histogram("particlepose_batch_inference_seconds", "device time of one batch",
                                        buckets=_LATENCY_BUCKETS, registry=r)
        self.batch_particles = Histogram("particlepose_batch_particles", "pose particles per batch",
                                         buckets=_PARTICLE_BUCKETS, registry=r)
        self.batch_requests = Histogram("particlepose_batch_requests", "frames per batch",
                                        buckets=_REQUEST_BUCKETS, registry=r)
        self.batch_failures = Counter("particlepose_batch_failures", "batches whose inference raised", registry=r)
        self.queue_depth = Gauge("particlepose_queue_depth", "frames waiting for a batch", registry=r)
        self.tracking = Counter("particlepose_tracking_objects", "tracked objects by outcome", ["state"], registry=r)
        self.active_streams = Gauge("particlepose_active_streams", "StreamEstimatePose calls in progress", registry=r)
        self.active_tracks = Gauge("particlepose_active_tracks", "objects tracked across the open streams", registry=r)
        self.rpcs_in_flight = Gauge("particlepose_rpcs_in_flight",
                                    "PoseEstimator RPCs in progress, streams included (at most `workers`)", registry=r)
        self._http = None

    def serve(self, host: str, port: int) -> int:
        """Serve ``/metrics`` on ``host:port`` (0: any free port); returns the bound port."""
        self._http, _ = start_http_server(port, addr=host, registry=self.registry)
        return self._http.server_port

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
