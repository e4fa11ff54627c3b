"""Streaming: one response per frame, in order; bad frames answered in-stream; warm starts."""
from __future__ import annotations

import grpc
import numpy as np
import pytest

from client import Frame, InferenceParams, PoseClient, TrackingOptions
from client.convert import frame_to_proto, tracking_to_proto
from client.stubs import pose_estimator_pb2 as pb
from model.data.pointcloud import backproject
from model.inference.types import EstimationRequest
from model.inference.types import InferenceParams as EngineParams
from model.inference.types import WarmStart
from service_helpers import BOX, CAMERA, box_pose, frame_of, raw_stub, render

PARAMS = InferenceParams(particles=4, steps=6, seed=2)


def sequence(server, n: int) -> list[Frame]:
    return [frame_of(render(server, shift=0.003 * k), params=PARAMS, request_id=f"f{k}") for k in range(n)]


def test_one_response_per_frame_in_order(server, client):
    results = list(client.stream(sequence(server, 5)))
    assert [r.request_id for r in results] == ["f0", "f1", "f2", "f3", "f4"]
    assert all(r.ok and r.objects[0].ok and r.objects[0].tracking == "" for r in results)


def test_a_bad_frame_gets_its_own_status_and_the_stream_goes_on(server, client):
    frames = sequence(server, 3)
    broken = frames[1]
    frames[1] = Frame(broken.depth[:-1], broken.depth_unit, broken.intrinsics, broken.objects, broken.params,
                      request_id="broken")
    results = list(client.stream(frames))
    assert [r.request_id for r in results] == ["f0", "broken", "f2"]
    assert results[1].code == grpc.StatusCode.INVALID_ARGUMENT and results[1].objects == []
    assert [v.field for v in results[1].violations] == ["depth.data"]
    assert results[0].ok and results[2].ok


def test_a_frame_the_client_cannot_encode_raises_its_own_error(server, client):
    frames = sequence(server, 2)
    frames[1] = Frame(frames[1].depth.astype(np.int64), "mm", frames[1].intrinsics, frames[1].objects)
    with pytest.raises(ValueError, match="expected uint16 or float"):
        list(client.stream(frames))
    assert client.estimate(frames[0]).ok  # the connection is still good


def test_warm_start_tracks_from_the_previous_pose(make_server):
    # Without the twins, which render once more where built (test_service_rpc.py counts them).
    server = make_server(icp="twins=0")
    encodes_before = server.estimator.object_encodes
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        results = list(client.stream(sequence(server, 4), TrackingOptions()))
    assert [r.objects[0].tracking for r in results] == ["initialised", "tracked", "tracked", "tracked"]
    # Render interval 1: the full search encodes at each of its 6 steps and at the end (7); each
    # warm start runs ceil(0.15 × 6) = 1 step, so 2 encodes; each run renders its refined poses
    # once more, and its ranking renders 3 × 2 draws.
    assert server.estimator.object_encodes - encodes_before == (7 + 1 + 6) + 3 * (2 + 1 + 6)
    for prev, cur in zip(results, results[1:]):
        # One small step from particles drawn around the previous pose stays near it.
        assert np.linalg.norm(cur.objects[0].best.t - prev.objects[0].best.t) < 0.1


def test_a_warm_start_runs_the_servers_tracking_particles_and_a_lost_one_the_requests_own(make_server):
    server = make_server(tracking_particles=2)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        tracked = list(c.stream(sequence(server, 3), TrackingOptions()))
        lost = list(c.stream(sequence(server, 2), TrackingOptions(lost_score_ratio=1e-9)))
    assert [len(r.objects[0].hypotheses) for r in tracked] == [PARAMS.particles, 2, 2]
    assert [r.objects[0].tracking for r in lost] == ["initialised", "recovered"]
    assert len(lost[1].objects[0].hypotheses) == PARAMS.particles


@pytest.mark.parametrize("sample", [40, 0])
def test_a_warm_start_encodes_the_servers_tracking_scene_sample(make_server, sample):
    server = make_server(tracking_scene_sample=sample)
    encoded = []
    encode = server.estimator.encode

    def spy(clouds, scene=False):
        if scene:
            encoded.append(clouds.shape[1])
        return encode(clouds, scene)
    server.estimator.encode = spy
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        results = list(c.stream(sequence(server, 3), TrackingOptions()))
    assert [r.objects[0].tracking for r in results] == ["initialised", "tracked", "tracked"]
    points = server.estimator.config.cloud.points
    assert encoded == [points, sample or points, sample or points]


@pytest.mark.parametrize("lost", [TrackingOptions(lost_score_ratio=1e-9), TrackingOptions(lost_fit_ratio=1e-9)],
                         ids=["score", "fit"])
def test_a_lost_track_falls_back_to_a_full_search(server, client, lost):
    # Any ratio below 1 makes nearly every warm start "lost"; a tiny one makes it certain.
    results = list(client.stream(sequence(server, 3), lost))
    assert [r.objects[0].tracking for r in results] == ["initialised", "recovered", "recovered"]
    assert all(r.objects[0].ok for r in results)
    # The recovered frames ran a warm start and then a full search: two batches' inference.
    full = list(client.stream(sequence(server, 3)))
    np.testing.assert_allclose(results[2].objects[0].best.t, full[2].objects[0].best.t, atol=1e-5)


def test_warm_start_off_mid_stream_forces_a_full_search(server):
    options = [TrackingOptions(), TrackingOptions(warm_start=False), TrackingOptions()]
    messages = [pb.StreamEstimatePoseRequest(frame=frame_to_proto(f), tracking=tracking_to_proto(o))
                for f, o in zip(sequence(server, 3), options)]
    states = [r.results[0].tracking for r in raw_stub(server).StreamEstimatePose(iter(messages), timeout=30)]
    assert states == [pb.TRACKING_STATE_INITIALISED, pb.TRACKING_STATE_UNSPECIFIED, pb.TRACKING_STATE_TRACKED]


def test_warm_start_particles_start_around_the_given_pose(make_server):
    # Without the half turns and the twins, which would turn some particles over onto the box's
    # twins (tests/model/inference/test_refine.py, test_twins.py); otherwise the shared server's settings.
    server = make_server(icp="flips=0,twins=0")
    view = render(server)
    R, t = box_pose()
    cloud = server.objects[BOX].cloud
    scene = backproject(view.depth_mm.astype(np.float32) / 1000, view.mask, CAMERA)
    request = EstimationRequest(scene, cloud, EngineParams(particles=16, steps=1, seed=0))
    # At t_start = t_min the forward noise (std 0.4° and 0.2 mm here) and the step are tiny:
    # every particle stays put.
    request.warm_start = WarmStart(R, t, start_time=1e-5, steps=1)
    (result,) = server.estimator.estimate_batch([request])
    for h in result.hypotheses:
        assert np.linalg.norm(h.t - t) < 0.002
        assert np.degrees(np.arccos(np.clip((np.trace(h.R.T @ R) - 1) / 2, -1, 1))) < 3.0
    again = server.estimator.estimate_batch([request])[0]
    np.testing.assert_array_equal(again.best.t, result.best.t)  # seeded: deterministic
    assert [h.rank for h in result.hypotheses] == list(range(1, 17))
