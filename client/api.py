"""The typed client: :class:`PoseClient` talks to a ParticlePose server over gRPC.

Example:
    >>> with PoseClient("127.0.0.1:50051") as client:            # doctest: +SKIP
    ...     client.wait_until_serving(timeout=30)
    ...     frame = Frame(depth_mm, "mm", Intrinsics(572.4, 573.6, 325.3, 242.0, 640, 480),
    ...                   [ObjectQuery(object_id=1, mask=mask)])
    ...     best = client.estimate(frame).objects[0].best
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

import grpc
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_status import rpc_status

from client.convert import (
    MaskEncoding,
    frame_result_from_proto,
    frame_to_proto,
    object_info_from_proto,
    server_info_from_proto,
    status_code,
    tracking_to_proto,
    violations_from_status,
)
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from client.types import FieldViolation, Frame, FrameResult, ObjectInfo, ServerInfo, TrackingOptions

SERVICE = "particlepose.v1.PoseEstimator"
# A 1080p float32 depth is 8.3 MB, past gRPC's 4 MB default.
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_T = TypeVar("_T")


class PoseServiceError(Exception):
    """A call the server refused or failed, with the rich error details it sent.

    ``violations`` name the request's bad fields (``google.rpc.BadRequest``); ``retry_delay``
    is the back-off in seconds the server asked for (``google.rpc.RetryInfo``), if any.
    """

    def __init__(self, code: grpc.StatusCode, message: str,
                 violations: list[FieldViolation] | None = None, retry_delay: float | None = None):
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message
        self.violations = violations or []
        self.retry_delay = retry_delay

    @classmethod
    def from_rpc_error(cls, error: grpc.RpcError) -> "PoseServiceError":
        status = rpc_status.from_call(error)  # type: ignore[arg-type]
        if status is None:
            return cls(error.code(), error.details() or "")  # type: ignore[attr-defined]
        retry_delay = None
        for detail in status.details:
            if detail.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
                info = error_details_pb2.RetryInfo()
                detail.Unpack(info)
                retry_delay = info.retry_delay.ToTimedelta().total_seconds()
        return cls(status_code(status.code), status.message, violations_from_status(status), retry_delay)


@dataclass(frozen=True)
class TlsConfig:
    """Client TLS: ``ca`` verifies the server (``None``: the system's roots); ``cert`` and
    ``key`` authenticate the client where the server asks for it (mutual TLS)."""

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    server_name: str | None = None  # overrides the name checked against the server's certificate

    def credentials(self) -> grpc.ChannelCredentials:
        if (self.cert is None) != (self.key is None):
            raise ValueError("tls: a client certificate and its key go together")

        def read(path: Path | None) -> bytes | None:
            return Path(path).read_bytes() if path is not None else None

        return grpc.ssl_channel_credentials(read(self.ca), read(self.key), read(self.cert))


class PoseClient:
    """A connection to one server. Thread-safe; close it (or use ``with``) when done.

    Args:
        target: ``host:port``, or any gRPC target such as ``dns:///name:port``.
        tls: TLS settings; ``None`` for a plaintext channel.
        timeout: default deadline of a unary call in seconds (``None``: no deadline).
        mask_encoding: how masks travel: ``"png"`` (small) or ``"raw"`` (no encoding cost).
        max_message_bytes: the largest message sent or received.
        lb_policy: gRPC's load-balancing policy across the addresses ``target`` resolves to:
            ``"round_robin"`` spreads calls over every replica behind a ``dns:///`` name of a
            headless Service; ``None`` keeps gRPC's default, ``pick_first`` (one address).
        token: bearer token sent with every call, for servers started with one (use TLS off
            loopback: the token is only as secret as the channel).
    """

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        tls: TlsConfig | None = None,
        timeout: float | None = 60.0,
        mask_encoding: MaskEncoding = "png",
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        lb_policy: str | None = None,
        token: str | None = None,
    ):
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ]
        if lb_policy is not None:
            options.append(("grpc.lb_policy_name", lb_policy))
        if tls is None:
            self._channel = grpc.insecure_channel(target, options=options)
        else:
            if tls.server_name:
                options.append(("grpc.ssl_target_name_override", tls.server_name))
            self._channel = grpc.secure_channel(target, tls.credentials(), options=options)
        self._stub = pb_grpc.PoseEstimatorStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self.timeout = timeout
        self.mask_encoding = mask_encoding
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None

    def __enter__(self) -> "PoseClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def _call(self, fn: Callable[[], _T]) -> _T:
        try:
            return fn()
        except grpc.RpcError as error:
            raise PoseServiceError.from_rpc_error(error) from None

    # -- estimation -----------------------------------------------------------------------------
    def estimate(self, frame: Frame, timeout: float | None = None) -> FrameResult:
        """Estimate the frame's objects. Raises :class:`PoseServiceError` when the call fails;
        an object that could not be estimated has its own non-OK ``code`` instead."""
        request = frame_to_proto(frame, self.mask_encoding)
        response = self._call(lambda: self._stub.EstimatePose(request, timeout=timeout or self.timeout,
                                                                metadata=self._metadata))
        return frame_result_from_proto(response)

    def stream(
        self, frames: Iterable[Frame], tracking: TrackingOptions | None = None, timeout: float | None = None
    ) -> Iterator[FrameResult]:
        """One result per frame, in order. With ``tracking``, the server warm-starts each object
        from its pose in the previous frame. ``timeout`` bounds the whole stream."""
        options = tracking_to_proto(tracking) if tracking is not None else None
        failure: list[Exception] = []  # gRPC turns an error in the request iterator into CANCELLED

        def requests() -> Iterator[pb.StreamEstimatePoseRequest]:
            try:
                for frame in frames:
                    yield pb.StreamEstimatePoseRequest(frame=frame_to_proto(frame, self.mask_encoding), tracking=options)
            except Exception as e:
                failure.append(e)
                raise

        responses = self._stub.StreamEstimatePose(requests(), timeout=timeout, metadata=self._metadata)
        while True:
            try:
                response = next(responses)
            except StopIteration:
                return
            except grpc.RpcError as error:
                if failure:
                    raise failure[0] from None
                raise PoseServiceError.from_rpc_error(error) from None
            yield frame_result_from_proto(response)

    # -- information ----------------------------------------------------------------------------
    def list_objects(self) -> list[ObjectInfo]:
        response = self._call(lambda: self._stub.ListObjects(pb.ListObjectsRequest(), timeout=self.timeout,
                                                             metadata=self._metadata))
        return [object_info_from_proto(o) for o in response.objects]

    def server_info(self) -> ServerInfo:
        return server_info_from_proto(
            self._call(lambda: self._stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=self.timeout,
                                                        metadata=self._metadata))
        )

    def health(self, service: str = "") -> str:
        """The health status name (``"SERVING"``, ``"NOT_SERVING"``, ...) of ``service``
        (``""``: the whole server)."""
        response = self._call(
            lambda: self._health.Check(health_pb2.HealthCheckRequest(service=service), timeout=self.timeout)
        )
        return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)

    def wait_until_serving(self, timeout: float, service: str = SERVICE) -> None:
        """Block until the server reports ``service`` SERVING (model loaded and warmed up).

        Raises TimeoutError after ``timeout`` seconds.
        """
        watch = self._health.Watch(
            health_pb2.HealthCheckRequest(service=service), timeout=timeout, wait_for_ready=True
        )
        try:
            for update in watch:
                if update.status == health_pb2.HealthCheckResponse.SERVING:
                    return
        except grpc.RpcError as error:
            if error.code() == grpc.StatusCode.DEADLINE_EXCEEDED:  # type: ignore[attr-defined]
                raise TimeoutError(f"{service} was not SERVING within {timeout} s") from None
            raise PoseServiceError.from_rpc_error(error) from None
        finally:
            watch.cancel()
        raise TimeoutError(f"the health watch of {service} ended before it was SERVING")
