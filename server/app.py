"""``particlepose serve``: the gRPC server, its health, reflection, metrics and lifecycle.

Start-up: the checkpoint and objects load first (a bad path fails at once, with the reason);
then the port opens with health NOT_SERVING, the batcher's worker runs one warm-up estimate,
and health turns SERVING. Shutdown (SIGTERM, SIGINT or :meth:`PoseServer.stop`): health turns
NOT_SERVING, new calls are refused, calls in flight get ``grace_s`` seconds to finish, and the
batcher works off what is queued.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import logging
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent import futures
from contextlib import contextmanager
from pathlib import Path

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from client.api import PoseClient
from client.convert import PROTOCOL_REVISION, SELECTIONS
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from model.inference.clean import CleanConfig
from model.inference.types import InferenceParams
from model.inference.latent_cache import symmetry_folders, table_label
from model.inference.pipeline import pipeline

from server import auth, logs
from server.batcher import Batcher, BatcherConfig
from server.settings import DEFAULT_OBJECTS, ConfigError, ServerConfig, add_arguments as add_config_arguments, config_from_args
from server.inference import Job, latent_cache_config, load_estimator, resolve_device, run_jobs, warmup_job
from server.limits import InFlightLimitInterceptor
from server.logs import event
from server.metrics import Metrics
from server.objects import load_objects
from server.servicer import PoseEstimatorServicer
from server.validation import Defaults, FrameBudget, Limits, TrackingDefaults, echoed_render_interval

log = logging.getLogger(__name__)
SERVICE = pb.DESCRIPTOR.services_by_name["PoseEstimator"].full_name
# RPC threads beyond `workers`. At most `workers` of them run PoseEstimator calls (the limit
# interceptor refuses the rest); the spare ones keep answering health checks and reflection, and
# refusing further calls, while every slot is held, e.g. by long tracking streams. A few suffice:
# each of those is answered at once, without waiting for the model.
SPARE_RPC_THREADS = 4
# gRPC's value for "no limit" on connection ages (a C int of milliseconds).
_GRPC_INT_MAX = 2**31 - 1


def connection_age_options(config: ServerConfig) -> list[tuple[str, int]]:
    """gRPC server options for ``max_connection_age_s`` (none when it is 0, i.e. off): after that
    age the server sends GOAWAY, so clients reconnect and re-resolve the name (and so find pods
    added since); calls still open then get ``grace_s`` more before the connection closes."""
    if config.max_connection_age_s == 0:
        return []

    def ms(seconds: float) -> int:
        return min(_GRPC_INT_MAX, max(1, round(seconds * 1000)))

    return [("grpc.max_connection_age_ms", ms(config.max_connection_age_s)),
            ("grpc.max_connection_age_grace_ms", ms(config.grace_s))]


def _version() -> str:
    try:
        return importlib.metadata.version("particlepose")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


class PoseServer:
    """One server. ``start()`` returns at once; ``stop()`` shuts down gracefully.

    Raises ConfigError from the constructor when the checkpoint, objects, device, TLS files or
    address do not work, with the reason.
    """

    def __init__(self, config: ServerConfig):
        if config.model:
            from model.network.bundle import BundleError, resolve_bundle

            try:
                bundle = resolve_bundle(config.model)
            except BundleError as e:
                raise ConfigError(str(e)) from None
            # Objects given alongside a bundle are served instead of its own (the generalist's use).
            objects = config.objects if Path(config.objects) != DEFAULT_OBJECTS else str(bundle.objects)
            config = dataclasses.replace(config, checkpoint=str(bundle.checkpoint), objects=objects)
        self.config = config
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        self.estimator, model_info = load_estimator(
            config.checkpoint, resolve_device(config.device), config.bf16, latent_cache_config(config), config.compile,
            pipeline(config.preset, config.sampler, config.refine, config.verify, config.icp, config.second_look),
            config.modes, config.tracking_light, config.runtime)
        self.objects = load_objects(config.objects, self.estimator.config.cloud.object_points,
                                    symmetry_folders(self.estimator.latent_cache))
        self.metrics = Metrics()
        self.batcher = Batcher(
            functools.partial(run_jobs, self.estimator),
            BatcherConfig(config.max_batch_particles, config.max_queue_delay_ms / 1e3, config.max_queue_size),
            self.metrics,
        )
        self.ready = threading.Event()
        self.shutdown_requested = threading.Event()  # set when warm-up fails, or by signal handlers
        self.warmup_error: BaseException | None = None
        self.metrics_port: int | None = None
        self._stopped = False
        self._stop_lock = threading.Lock()
        self._health = health.HealthServicer(
            experimental_non_blocking=True, experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=1)
        )
        self._defaults = Defaults(config.default_particles, config.full_search_steps, config.default_render_interval,
                                  config.selection, config.default_num_hypotheses, config.default_max_modes,
                                  latent_cache=self.estimator.latent_cache is not None)
        self.budget = FrameBudget(config.frame_budget_ms, config.default_particles * config.full_search_steps) \
            if config.frame_budget_ms > 0 else None
        limits = Limits(config.max_particles, config.max_steps, config.max_objects_per_request,
                        config.max_batch_particles, config.min_scene_points,
                        CleanConfig() if config.clean_masks else None, self.budget)
        self.auth_token = auth.resolve_token(config)  # None: calls need no token
        # No maximum_concurrent_rpcs: gRPC would count health checks against it too. The limit
        # interceptor refuses PoseEstimator calls beyond `workers` instead, and the spare threads
        # serve what it does not count (health, reflection) and the refusals themselves.
        self._limit = InFlightLimitInterceptor(config.workers, self.metrics)
        self._server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=config.workers + SPARE_RPC_THREADS, thread_name_prefix="rpc"),
            options=[
                ("grpc.max_receive_message_length", config.max_receive_message_bytes),
                ("grpc.max_send_message_length", config.max_send_message_bytes),
                ("grpc.so_reuseport", 0),  # a port in use must fail to bind, not be shared
                *connection_age_options(config),
            ],
            # Authentication first: a call without the token is refused before it takes a slot.
            interceptors=[*auth.interceptors(self.auth_token, self.metrics), self._limit],
        )
        servicer = PoseEstimatorServicer(
            objects=self.objects, batcher=self.batcher, metrics=self.metrics, defaults=self._defaults, limits=limits,
            tracking=TrackingDefaults(config.tracking_start_time, config.tracking_lost_score_ratio,
                                      config.tracking_lost_fit_ratio, config.tracking_particles,
                                      config.tracking_scene_sample or None),
            info=self._server_info(model_info, limits), ready=self.ready,
        )
        pb_grpc.add_PoseEstimatorServicer_to_server(servicer, self._server)
        health_pb2_grpc.add_HealthServicer_to_server(self._health, self._server)
        reflection.enable_server_reflection((SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME), self._server)
        self.port = self._bind()

    def _server_info(self, model_info: pb.ModelInfo, limits: Limits) -> pb.ServerInfo:
        c, d = self.config, self._defaults
        return pb.ServerInfo(
            server_version=_version(),
            model=model_info,
            objects=[self.objects[k].info() for k in sorted(self.objects)],
            limits=pb.ServerLimits(
                max_particles=limits.max_particles, max_steps=limits.max_steps,
                max_objects_per_request=limits.max_objects_per_request,
                max_batch_particles=limits.max_batch_particles, max_queue_delay_ms=c.max_queue_delay_ms,
                max_queue_size=c.max_queue_size, max_receive_message_bytes=c.max_receive_message_bytes,
                max_send_message_bytes=c.max_send_message_bytes, min_scene_points=limits.min_scene_points,
                frame_budget_ms=c.frame_budget_ms,
            ),
            defaults=pb.InferenceParams(
                particles=d.particles, steps=d.steps, render_interval=echoed_render_interval(d.render_interval, d.latent_cache),
                selection=SELECTIONS[d.selection],
                num_hypotheses=d.num_hypotheses, max_modes=d.max_modes,
            ),
            tracking_defaults=pb.TrackingOptions(start_time=c.tracking_start_time,
                                                 lost_score_ratio=c.tracking_lost_score_ratio,
                                                 lost_fit_ratio=c.tracking_lost_fit_ratio),
            protocol_revision=PROTOCOL_REVISION,
            preset=c.preset,
            mode_tolerances=pb.ModeTolerances(rotation_deg=c.mode_rotation_deg, translation=c.mode_translation,
                                              residual=c.mode_residual, violation=c.mode_violation,
                                              near_symmetric_only=c.mode_near_symmetric_only),
        )

    def _bind(self) -> int:
        c = self.config
        address = f"[{c.host}]:{c.port}" if ":" in c.host else f"{c.host}:{c.port}"
        try:
            if c.tls:
                def read(name: str) -> bytes:
                    try:
                        return Path(getattr(c, name)).read_bytes()
                    except OSError as e:
                        raise ConfigError(f"{name}: cannot read {getattr(c, name)} ({e.strerror})") from None

                ca = read("tls_client_ca") if c.tls_client_ca else None
                credentials = grpc.ssl_server_credentials(
                    [(read("tls_key"), read("tls_cert"))], root_certificates=ca, require_client_auth=ca is not None
                )
                port = self._server.add_secure_port(address, credentials)
            else:
                port = self._server.add_insecure_port(address)
        except RuntimeError as e:
            raise ConfigError(f"cannot listen on {address}: {e}") from None
        if port == 0:
            raise ConfigError(f"cannot listen on {address}")
        return port

    def start(self) -> None:
        for name in ("", SERVICE):
            self._health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        if self.config.metrics_port >= 0:
            self.metrics_port = self.metrics.serve(self.config.metrics_host, self.config.metrics_port)
        self._server.start()
        event(log, logging.INFO, "listening", port=self.port, tls=self.config.tls, metrics_port=self.metrics_port,
              objects=sorted(self.objects), model=self.estimator.config.name, device=str(self.estimator.device))
        d = self._defaults
        first = self.objects[min(self.objects)]
        # Two steps run every code path (render, encode, score, update) at a fraction of the cost.
        job = warmup_job(first, InferenceParams(particles=d.particles, steps=min(d.steps, 2), render_interval=1))
        self.batcher.start(warmup=lambda: self._warm_up(job), on_ready=self._on_ready)

    def _warm_up(self, job: Job) -> None:
        self.estimator.warm_up()
        if self.estimator.latent_cache is not None:
            for obj_id, served in self.objects.items():  # tables before SERVING: no request pays for one
                with table_label(f"obj {obj_id}"):
                    self.estimator.prepare(served.cloud)
        run_jobs(self.estimator, [job])
        if self.budget is not None:
            # Timed after the first run, which paid for what a first call costs: the rate of a
            # full search as requests will run it, every particle through every step and what follows.
            d = self._defaults
            full = dataclasses.replace(job, request=dataclasses.replace(
                job.request, params=dataclasses.replace(job.request.params, steps=d.steps)))
            start = time.perf_counter()
            run_jobs(self.estimator, [full])
            self.budget.ms_per_particle_step = (time.perf_counter() - start) * 1e3 / (d.particles * d.steps)

    def _on_ready(self, error: BaseException | None) -> None:
        if error is not None:
            self.warmup_error = error
            log.error("warm-up failed; the server stays NOT_SERVING", exc_info=error)
            self.shutdown_requested.set()
            return
        self.ready.set()
        for name in ("", SERVICE):
            self._health.set(name, health_pb2.HealthCheckResponse.SERVING)
        event(log, logging.INFO, "serving", port=self.port)

    def stop(self, grace: float | None = None) -> None:
        """Refuse new calls, give those in flight ``grace`` seconds (default: the config's), then
        stop the batcher and the metrics endpoint. Safe to call more than once."""
        with self._stop_lock:
            if self._stopped:
                return
            self._stopped = True
        grace = self.config.grace_s if grace is None else grace
        event(log, logging.INFO, "stopping", grace_s=grace)
        self._health.enter_graceful_shutdown()
        self._server.stop(grace).wait()
        self.batcher.close()
        self.metrics.close()
        event(log, logging.INFO, "stopped")


@contextmanager
def serving(server: PoseServer, timeout: float | None = None, ready_timeout: float = 300.0) -> Iterator[PoseClient]:
    """Start ``server``, yield a client of it (unary deadline ``timeout``) once it is SERVING,
    and stop the server afterwards."""
    server.start()
    try:
        with PoseClient(f"127.0.0.1:{server.port}", timeout=timeout, token=server.auth_token) as client:
            client.wait_until_serving(timeout=ready_timeout)
            yield client
    finally:
        server.stop()


# -- command line ---------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
        logs.configure(config.log_level)
        server = PoseServer(config)
    except ConfigError as e:
        print(f"particlepose serve: {e}", file=sys.stderr)
        return 2
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: server.shutdown_requested.set())
    server.start()
    # A signal may land on one of gRPC's threads; Python runs its handler only when the main
    # thread next executes bytecode, which an untimed wait would never let it do.
    while not server.shutdown_requested.wait(timeout=0.5):
        pass
    server.stop()
    return 1 if server.warmup_error is not None else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m server", description="Serve the ParticlePose gRPC API.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
