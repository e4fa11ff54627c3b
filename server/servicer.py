"""The ``particlepose.v1.PoseEstimator`` service: translates messages to engine jobs and back.

Checks and decoding live in :mod:`server.validation`, batching in :mod:`server.batcher`,
warm starts in :mod:`server.tracking`, a stream's decoding one frame ahead in
:mod:`server.readahead`; this module wires them per call.
"""
from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import CancelledError
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import replace

import grpc
from grpc_status import rpc_status

from client.convert import RANK_KEY_KINDS, axis_to_proto, box_to_proto, encode_mask, pose_to_proto
from client.stubs import pose_estimator_pb2 as pb
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from model.data.pointcloud import CameraIntrinsics
from model.inference.modes import first_modes
from model.inference.types import EstimationRequest, EstimationResult, WarmStart

from server.batcher import BatchFailed, Batcher, BatchStats, Closed, Expired, QueueFull, WorkItem
from server.inference import Job
from server.logs import event
from server.metrics import Metrics
from server.objects import ServedObject
from server.readahead import Arrival, read_ahead
from server.tracking import Track, is_lost, restart_on_camera_change
from server.validation import (
    Defaults,
    Limits,
    PreparedFrame,
    PreparedObject,
    RequestError,
    TrackingDefaults,
    TrackingSettings,
    params_to_proto,
    prepare_frame,
    resolve_tracking,
)

log = logging.getLogger(__name__)
# Errors after which a stream cannot go on: the call itself is over or the server is stopping.
# grpc reports a call without a deadline as one that far away; waits that long overflow.
_NO_DEADLINE_S = 1e7
_STREAM_FATAL = (grpc.StatusCode.CANCELLED, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.UNAVAILABLE)


def _tracking_state(warm: bool, job: Job, lost: bool, reset: bool) -> int:
    if not warm:
        return pb.TRACKING_STATE_UNSPECIFIED
    if job.warm_start is None:
        return pb.TRACKING_STATE_RESET if reset else pb.TRACKING_STATE_INITIALISED
    return pb.TRACKING_STATE_RECOVERED if lost else pb.TRACKING_STATE_TRACKED


class _Watch:
    """Takes a call's queued work out of the queue as soon as the call ends (cancelled by the
    client, past its deadline, or the server stopping)."""

    def __init__(self, batcher: Batcher, context: grpc.ServicerContext):
        self._batcher = batcher
        self._context = context
        self._item: WorkItem | None = None
        context.add_callback(self._on_done)

    def track(self, item: WorkItem | None) -> None:
        self._item = item
        # The call may have ended before the callback could see this item.
        if item is not None and not self._context.is_active():
            self._batcher.cancel(item)

    def _on_done(self) -> None:
        item = self._item
        if item is not None:
            self._batcher.cancel(item)


class PoseEstimatorServicer(pb_grpc.PoseEstimatorServicer):
    def __init__(
        self,
        *,
        objects: dict[int, ServedObject],
        batcher: Batcher[Job, EstimationResult],
        metrics: Metrics,
        defaults: Defaults,
        limits: Limits,
        tracking: TrackingDefaults,
        info: pb.ServerInfo,
        ready: threading.Event,
    ):
        self._objects = objects
        self._batcher = batcher
        self._metrics = metrics
        self._defaults = defaults
        self._limits = limits
        self._tracking = tracking
        self._info = info
        self._ready = ready

    # -- RPCs -----------------------------------------------------------------------------------
    def EstimatePose(self, request: pb.EstimatePoseRequest, context: grpc.ServicerContext) -> pb.EstimatePoseResponse:
        method = "EstimatePose"
        self._metrics.requests.labels(method).inc()
        try:
            return self._frame(method, request, context, _Watch(self._batcher, context), None, None)
        except RequestError as e:
            context.abort_with_status(rpc_status.to_status(e.to_status()))

    def StreamEstimatePose(self, request_iterator, context: grpc.ServicerContext):
        method = "StreamEstimatePose"
        self._metrics.requests.labels(method).inc()
        watch = _Watch(self._batcher, context)
        tracks: dict[tuple[int, int], Track] = {}
        self._metrics.active_streams.inc()
        # However the stream ends (client gone mid-frame, abort, generator closed unconsumed),
        # its tracks and its place among the active streams are given back.
        try:
            for arrival in read_ahead(request_iterator, self._prepare_message):
                message = arrival.message
                before = len(tracks)
                try:
                    response = self._frame(method, message.frame, context, watch, tracks, message.tracking, arrival)
                except RequestError as e:
                    if e.code in _STREAM_FATAL:
                        context.abort_with_status(rpc_status.to_status(e.to_status()))
                    response = pb.EstimatePoseResponse(request_id=message.frame.request_id, status=e.to_status())
                finally:
                    self._metrics.active_tracks.inc(len(tracks) - before)
                yield response
        finally:
            self._metrics.active_tracks.dec(len(tracks))
            self._metrics.active_streams.dec()

    def ListObjects(self, request: pb.ListObjectsRequest, context: grpc.ServicerContext) -> pb.ListObjectsResponse:
        self._metrics.requests.labels("ListObjects").inc()
        return pb.ListObjectsResponse(objects=self._info.objects)

    def GetServerInfo(self, request: pb.GetServerInfoRequest, context: grpc.ServicerContext) -> pb.ServerInfo:
        self._metrics.requests.labels("GetServerInfo").inc()
        return self._info

    # -- one frame ------------------------------------------------------------------------------
    def _prepare_message(self, message: pb.StreamEstimatePoseRequest) -> PreparedFrame:
        return prepare_frame(message.frame, self._objects, self._defaults, self._limits)

    def _check_ready(self) -> None:
        if not self._ready.is_set():
            raise RequestError(grpc.StatusCode.UNAVAILABLE,
                               "the model is loading and warming up; watch grpc.health.v1.Health for SERVING")

    def _frame(
        self,
        method: str,
        request: pb.EstimatePoseRequest,
        context: grpc.ServicerContext,
        watch: _Watch,
        tracks: dict[tuple[int, int], Track] | None,
        tracking_msg: pb.TrackingOptions | None,
        arrival: Arrival | None = None,
    ) -> pb.EstimatePoseResponse:
        """Estimate one frame; ``tracks`` (streams only) holds each object's last pose and is
        updated; ``arrival``: the frame already prepared (streams, :mod:`server.readahead`).
        Raises RequestError when the frame as a whole fails."""
        # A frame prepared ahead counts as though prepared when its turn came: its time is the work
        # done on it, not its wait behind the frame before (as an unprepared stream's never was).
        received = time.monotonic() - (arrival.prepare_s if arrival is not None else 0.0)
        self._metrics.frames.labels(method).inc()
        try:
            response = self._estimate(request, context, watch, tracks, tracking_msg, received, arrival)
        except RequestError as e:
            self._metrics.errors.labels(method, e.code.name).inc()
            self._metrics.latency.labels(method).observe(time.monotonic() - received)
            event(log, logging.WARNING, "frame refused", method=method, request_id=request.request_id,
                  code=e.code.name, error=e.message)
            raise
        self._metrics.latency.labels(method).observe(time.monotonic() - received)
        t = response.timing
        event(log, logging.INFO, "frame", method=method, request_id=request.request_id, code="OK",
              objects=len(response.results), failed=sum(r.status.code != 0 for r in response.results),
              total_ms=round(t.total_ms, 3), queue_ms=round(t.queue_ms, 3), inference_ms=round(t.inference_ms, 3),
              batch_requests=t.batch_requests, batch_particles=t.batch_particles)
        return response

    def _estimate(self, request, context, watch, tracks, tracking_msg, received: float,
                  arrival: Arrival | None) -> pb.EstimatePoseResponse:
        self._check_ready()
        preparing = time.monotonic()
        frame = arrival.frame() if arrival is not None else prepare_frame(request, self._objects, self._defaults,
                                                                         self._limits)
        tracking: TrackingSettings | None = None
        if tracking_msg is not None:
            tracking = resolve_tracking(tracking_msg, frame.params, self._tracking, self._limits)
        preprocess_s = time.monotonic() - preparing + (arrival.prepare_s if arrival is not None else 0.0)
        ready = [o for o in frame.objects if o.error is None]
        warm = tracks is not None and tracking is not None and tracking.warm_start
        camera = frame.view.intrinsics
        reset = restart_on_camera_change(tracks, camera) if tracks else set()
        jobs = []
        for o in ready:
            track = tracks.get(o.key) if warm else None
            start = (WarmStart(track.R, track.t, tracking.start_time, tracking.steps, track.others,
                               scene_sample=self._tracking.scene_sample) if track else None)
            params = replace(frame.params, particles=min(frame.params.particles, self._tracking.particles)) if track \
                else frame.params
            jobs.append(Job(EstimationRequest(o.scene_points, o.served.cloud, params, view=frame.view, region=o.region),
                            start))
        results, stats = self._run(jobs, context, watch) if jobs else ([], [])
        renders = sum(r.object_encodes for r in results)
        lost: list[int] = []
        if warm:
            lost = [i for i, job in enumerate(jobs)
                    if job.warm_start is not None
                    and is_lost(results[i], tracks[ready[i].key], tracking.lost_score_ratio, tracking.lost_fit_ratio)]
            if lost:
                # A full search again, with the request's own particles.
                redo, more = self._run([Job(replace(jobs[i].request, params=frame.params)) for i in lost], context, watch)
                renders += sum(r.object_encodes for r in redo)
                for i, result in zip(lost, redo):
                    results[i] = result
                stats += more
        states = {}
        for i, o in enumerate(ready):
            states[o.key] = _tracking_state(warm, jobs[i], i in lost, o.key in reset)
            if warm:
                self._metrics.tracking.labels(pb.TrackingState.Name(states[o.key])).inc()
        if tracks is not None:
            self._update_tracks(tracks, ready, jobs, results, lost, camera)
        by_key = {o.key: r for o, r in zip(ready, results)}
        response = pb.EstimatePoseResponse(
            request_id=request.request_id,
            results=[self._object_result(o, by_key.get(o.key), states.get(o.key, 0), frame.max_modes)
                     for o in frame.objects],
            params=params_to_proto(frame.params, frame.max_modes, self._defaults.latent_cache),
        )
        timing = response.timing
        timing.object_renders = renders
        timing.preprocess_ms = preprocess_s * 1e3
        timing.queue_ms = sum(s.queue_s for s in stats) * 1e3
        timing.inference_ms = sum(s.inference_s for s in stats) * 1e3
        if stats:
            timing.batch_requests, timing.batch_particles = stats[0].requests, stats[0].particles
        timing.total_ms = (time.monotonic() - received) * 1e3
        return response

    def _run(self, jobs: list[Job], context: grpc.ServicerContext, watch: _Watch) -> tuple[list[EstimationResult], list[BatchStats]]:
        """Queue one frame's jobs and wait for them, within the call's deadline."""
        remaining = context.time_remaining()
        if remaining is not None and remaining > _NO_DEADLINE_S:
            remaining = None
        item = WorkItem(jobs, deadline=None if remaining is None else time.monotonic() + remaining)
        try:
            future = self._batcher.submit(item)
        except QueueFull as e:
            raise RequestError(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{e}; retry later",
                               retry_delay_s=max(self._batcher.last_inference_s, self._batcher.config.max_queue_delay_s)) from None
        except Closed as e:
            raise RequestError(grpc.StatusCode.UNAVAILABLE, str(e)) from None
        watch.track(item)
        try:
            output = future.result(timeout=remaining)
        except FutureTimeout:
            self._batcher.cancel(item)
            raise RequestError(grpc.StatusCode.DEADLINE_EXCEEDED, "the deadline passed before the frame was estimated") from None
        except Expired as e:
            raise RequestError(grpc.StatusCode.DEADLINE_EXCEEDED, str(e)) from None
        except CancelledError:
            raise RequestError(grpc.StatusCode.CANCELLED, "the call was cancelled") from None
        except BatchFailed as e:
            raise RequestError(grpc.StatusCode.INTERNAL, str(e)) from None
        finally:
            watch.track(None)
        return output.results, [output.stats]

    @staticmethod
    def _update_tracks(tracks: dict[tuple[int, int], Track], ready: list[PreparedObject], jobs: list[Job],
                       results: list[EstimationResult], lost: list[int], camera: CameraIntrinsics) -> None:
        """Each estimated object's track restarts from its selected pose (and the modes
        indistinguishable from it); a full search also sets the yardsticks of :func:`is_lost`.
        Objects missing or failed in this frame lose their track."""
        new = {}
        for i, o in enumerate(ready):
            full = jobs[i].warm_start is None or i in lost
            new[o.key] = Track.of(results[i], camera, None if full else tracks[o.key])
        tracks.clear()
        tracks.update(new)

    def _object_result(self, o: PreparedObject, result: EstimationResult | None, state: int,
                       max_modes: int) -> pb.ObjectResult:
        """The object's result message: its hypotheses, its first ``max_modes`` modes (0: all), its
        clipped box and, where the query asked for it, the mask it was estimated from."""
        msg = pb.ObjectResult(object_id=o.object_id, instance=o.instance, tracking=state, scene_points=o.valid_pixels,
                              box=box_to_proto(o.box) if o.box is not None else None, box_clipped=o.box_clipped)
        if o.error is not None:
            msg.status.CopyFrom(o.error.to_status())
            self._metrics.object_errors.labels(o.error.code.name).inc()
            return msg
        assert result is not None
        kind = RANK_KEY_KINDS[result.rank_key_kind]
        denoising = result.score_key_kind == "denoising_error"
        msg.object_renders = result.object_encodes
        msg.second_look_dropped = result.second_look_dropped
        if o.return_mask:
            msg.mask_png = encode_mask(o.mask).png
        for h in result.hypotheses:
            msg.hypotheses.append(pb.Hypothesis(pose=pose_to_proto(h.R, h.t), score_norm=h.score_norm,
                                                latent_distance=h.latent_distance, rank=h.rank,
                                                free_space_violation=h.free_space_violation,
                                                rank_key=h.rank_key, rank_key_kind=kind,
                                                denoising_error=h.score_key if denoising else None,
                                                fit_residual=h.fit_residual))
        msg.selected_pose.CopyFrom(msg.hypotheses[0].pose)
        for rank, m in enumerate(first_modes(result.modes, max_modes), start=1):
            h = m.hypothesis
            msg.modes.append(pb.Mode(pose=pose_to_proto(h.R, h.t), rank=rank, rank_key=h.rank_key,
                                     hypothesis_rank=h.rank, support=m.support, fit_residual=h.fit_residual,
                                     free_space_violation=h.free_space_violation,
                                     indistinguishable_from=[j + 1 for j in m.indistinguishable_from],
                                     free_axis=axis_to_proto(m.free_axis), indistinguishable_left_out=m.left_out))
        return msg
