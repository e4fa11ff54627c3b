"""Optional bearer-token authentication, as a gRPC server interceptor.

With a token configured, every call must carry the metadata ``authorization: Bearer <token>``;
a call without it, or with another token, ends UNAUTHENTICATED before any servicer code runs.
Health checks (``grpc.health.v1.Health``) pass without a token so that load balancers and
orchestrators can probe the server. The token comes from ``auth_token`` (flag or config file),
else ``auth_token_file``, else the environment variable ``PARTICLEPOSE_AUTH_TOKEN``; with none of
them the server asks for no token.

A bearer token is only as secret as the channel: off loopback, serve TLS too.
"""
from __future__ import annotations

import hmac
import logging
import os
import re
from pathlib import Path

import grpc

from server.settings import ConfigError, ServerConfig
from server.logs import event
from server.metrics import Metrics

log = logging.getLogger(__name__)
TOKEN_ENV = "PARTICLEPOSE_AUTH_TOKEN"
OPEN_PREFIXES = ("/grpc.health.v1.Health/",)
# It travels as a gRPC metadata value, which must be printable ASCII.
_TOKEN = re.compile(r"[\x21-\x7e]+")
HANDLERS = {
    (False, False): grpc.unary_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}


def resolve_token(config: ServerConfig) -> str | None:
    """The configured token, or None for no authentication. Raises ConfigError for an unreadable
    file or an empty or unsendable token."""
    if config.auth_token:
        token, where = config.auth_token, "auth_token"
    elif config.auth_token_file:
        try:
            token = Path(config.auth_token_file).read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"auth_token_file: cannot read {config.auth_token_file} ({e})") from None
        where = f"auth_token_file {config.auth_token_file}"
    elif os.environ.get(TOKEN_ENV):
        token, where = os.environ[TOKEN_ENV], TOKEN_ENV
    else:
        return None
    token = token.strip()
    if not token:
        raise ConfigError(f"{where}: the token is empty")
    if not _TOKEN.fullmatch(token):
        raise ConfigError(f"{where}: a token must be printable ASCII without spaces")
    return token


class BearerTokenInterceptor(grpc.ServerInterceptor):
    def __init__(self, token: str, metrics: Metrics):
        self._token = token.encode()
        self._metrics = metrics

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(OPEN_PREFIXES):
            return continuation(handler_call_details)
        problem = self._problem(handler_call_details.invocation_metadata or ())
        if problem is None:
            return continuation(handler_call_details)
        name = method.rsplit("/", 1)[-1]
        self._metrics.errors.labels(name, grpc.StatusCode.UNAUTHENTICATED.name).inc()
        event(log, logging.WARNING, "unauthenticated", method=name, error=problem)
        return _refusal(continuation(handler_call_details), problem)

    def _problem(self, metadata) -> str | None:
        values = [value for key, value in metadata if key == "authorization"]
        if not values:
            return "this server needs a bearer token: send the metadata 'authorization: Bearer <token>'"
        scheme, _, credential = str(values[0]).partition(" ")
        if scheme.lower() != "bearer":
            return f"authorization: expected the Bearer scheme, got {scheme[:16]!r}"
        # Constant time: the comparison must not tell an attacker how much of a guess was right.
        if len(values) > 1 or not hmac.compare_digest(credential.strip().encode(), self._token):
            return "authorization: the bearer token is not valid"
        return None


def _refusal(handler: grpc.RpcMethodHandler | None, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same shape as ``handler`` that only refuses. An unknown method is refused
    the same way, so that calls without the token learn nothing about what the server offers."""

    def refuse(request_or_iterator, context: grpc.ServicerContext):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    if handler is None:
        return grpc.unary_unary_rpc_method_handler(refuse)
    make = HANDLERS[(handler.request_streaming, handler.response_streaming)]
    return make(refuse, request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer)


def interceptors(token: str | None, metrics: Metrics) -> list[grpc.ServerInterceptor]:
    return [] if token is None else [BearerTokenInterceptor(token, metrics)]
