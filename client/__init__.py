"""The ParticlePose client: a typed Python library (numpy in, numpy out, no torch) and the
``particlepose-client`` command.

Example:
    >>> from client import PoseClient, Frame, Intrinsics, ObjectQuery      # doctest: +SKIP
    >>> with PoseClient("127.0.0.1:50051") as c:                           # doctest: +SKIP
    ...     result = c.estimate(Frame(depth_mm, "mm", Intrinsics(572.4, 573.6, 325.3, 242.0, 640, 480),
    ...                               [ObjectQuery(1, mask)]))
"""
from client.api import PoseClient, PoseServiceError, TlsConfig
from client.types import (
    Axis,
    Box,
    FieldViolation,
    Frame,
    FrameResult,
    Hypothesis,
    InferenceParams,
    Intrinsics,
    Mode,
    NearSymmetries,
    ObjectInfo,
    ObjectQuery,
    ObjectResult,
    ServerInfo,
    ServerLimits,
    Timing,
    TrackingOptions,
)

__all__ = [
    "Axis", "Box", "FieldViolation", "Frame", "FrameResult", "Hypothesis", "InferenceParams", "Intrinsics", "Mode",
    "NearSymmetries", "ObjectInfo", "ObjectQuery", "ObjectResult", "PoseClient", "PoseServiceError", "ServerInfo",
    "ServerLimits", "Timing", "TlsConfig", "TrackingOptions",
]
