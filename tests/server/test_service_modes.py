"""Modes on the wire (revision 5): the hypotheses grouped into the poses the depth tells apart, the
request's max_modes, the server's tolerances, and tracks that keep indistinguishable modes alive
or restart when the camera changes."""
from __future__ import annotations

import copy
import dataclasses
import json

import grpc
import numpy as np
import pytest
import trimesh

from client import InferenceParams, PoseClient, TrackingOptions
from client.api import PoseServiceError
from client.convert import result_to_dict
from client.types import Frame, Intrinsics, ObjectQuery
from model.data.objects import make_object, save_models
from model.data.pointcloud import backproject
from model.inference.types import EstimationRequest, EstimationResult, Hypothesis, PoseMode, WarmStart
from model.inference.types import InferenceParams as EngineParams
from particlepose.bench.frames import View, render_view
from server.settings import ConfigError, ServerConfig
from server.tracking import Track
from service_helpers import BOX, CAMERA, CYLINDER, INTRINSICS, box_pose, frame_of, render, two_objects

PARAMS = InferenceParams(particles=12, steps=6, seed=3)


def test_every_particle_falls_in_one_mode_and_the_first_mode_is_the_selected_pose(server, client):
    result = client.estimate(frame_of(render(server), params=PARAMS))
    obj = result.objects[0]
    assert obj.ok and obj.modes
    assert sum(m.support for m in obj.modes) == PARAMS.particles
    assert [m.rank for m in obj.modes] == list(range(1, len(obj.modes) + 1))
    first = obj.modes[0]
    np.testing.assert_array_equal(first.R, obj.best.R)
    np.testing.assert_array_equal(first.t, obj.best.t)
    assert first.hypothesis_rank == 1 and first.rank_key == obj.best.rank_key
    # Sorted by the ranking rule; each mode's pose is one of the hypotheses, with its values.
    assert [m.rank_key for m in obj.modes] == sorted(m.rank_key for m in obj.modes)
    by_rank = {h.rank: h for h in obj.hypotheses}
    for m in obj.modes:
        h = by_rank[m.hypothesis_rank]
        np.testing.assert_array_equal(m.t, h.t)
        assert m.fit_residual == h.fit_residual and m.free_space_violation == h.free_space_violation
        for j in m.indistinguishable_from:  # a symmetric relation between returned modes
            assert j != m.rank and m.rank in obj.modes[j - 1].indistinguishable_from
    assert result.params.max_modes == 0  # the server's default: every mode


@pytest.mark.parametrize("asked", [1, 2, 10_000])
def test_max_modes_caps_the_modes_and_a_count_above_them_returns_them_all(server, client, asked):
    every = client.estimate(frame_of(render(server), params=PARAMS)).objects[0].modes
    capped = client.estimate(frame_of(render(server), params=dataclasses.replace(PARAMS, max_modes=asked)))
    modes = capped.objects[0].modes
    assert len(modes) == min(asked, len(every))
    assert [m.rank_key for m in modes] == [m.rank_key for m in every[: len(modes)]]
    assert all(j <= len(modes) for m in modes for j in m.indistinguishable_from)
    assert capped.params.max_modes == asked


def test_a_negative_max_modes_is_refused_naming_the_field_and_the_server_goes_on(server, client):
    with pytest.raises(PoseServiceError) as e:
        client.estimate(frame_of(render(server), params=dataclasses.replace(PARAMS, max_modes=-1)))
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert [v.field for v in e.value.violations] == ["params.max_modes"]
    assert client.estimate(frame_of(render(server), params=PARAMS)).objects[0].ok


def test_modes_reach_the_json_and_server_info_says_the_tolerances(server, client):
    out = result_to_dict(client.estimate(frame_of(render(server), params=PARAMS)))
    modes = json.loads(json.dumps(out))["objects"][0]["modes"]
    assert modes and {"rank", "R", "t", "support", "fit_residual", "indistinguishable_from"} <= set(modes[0])
    info = client.server_info()
    assert info.protocol_revision >= 5
    c = server.config
    assert (info.mode_tolerances.rotation_deg, info.mode_tolerances.residual) == (c.mode_rotation_deg, c.mode_residual)
    assert server.estimator.modes == c.modes


@pytest.mark.parametrize("name", ["mode_rotation_deg", "mode_translation", "mode_residual", "mode_violation"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_a_tolerance_not_finite_or_not_positive_stops_the_server_naming_it(base_config, name, value):
    with pytest.raises(ConfigError, match=name):
        dataclasses.replace(base_config, **{name: value})


def test_a_track_keeps_the_modes_indistinguishable_from_the_first_of_every_mode_the_result_holds():
    def hyp(z: float) -> Hypothesis:
        return Hypothesis(np.eye(3), np.array([0.0, 0.0, z]), 1.0, 1.0, 0.01, 3.0, 1, 0)

    # The first mode fits as well as the third (z = 0.7), not as the second; a response cut to
    # max_modes = 1 leaves both out, the track reads them from the result.
    modes = [PoseMode(hyp(0.5), 3, (2,)), PoseMode(hyp(0.6), 2, ()), PoseMode(hyp(0.7), 1, (0,))]
    result = EstimationResult([hyp(0.5)], "joint", "denoising_error", 0, 0.0, modes=modes)
    track = Track.of(result, CAMERA)
    assert track.t[2] == 0.5 and [t[2] for _, t in track.others] == [0.7] and track.camera == CAMERA


def face_on(server) -> View:
    """The box seen square on its largest face: its half turns cast the same depth, so that the
    first mode of FACE_ON's estimate has modes the depth cannot tell from it."""
    return render_view(server.objects[BOX].model, np.eye(3), np.array([0.0, 0.0, 0.35]), CAMERA)


FACE_ON = InferenceParams(particles=12, steps=6, seed=0)


def test_a_response_cut_to_max_modes_flags_only_the_modes_it_keeps(server, client):
    view = face_on(server)
    every = client.estimate(frame_of(view, params=FACE_ON)).objects[0]
    one = client.estimate(frame_of(view, params=dataclasses.replace(FACE_ON, max_modes=1))).objects[0]
    assert len(every.modes) > 1 and every.modes[0].indistinguishable_from  # twins the cut leaves out
    assert len(one.modes) == 1 and tuple(one.modes[0].indistinguishable_from) == ()
    np.testing.assert_array_equal(one.modes[0].R, every.modes[0].R)
    np.testing.assert_array_equal(one.modes[0].t, every.modes[0].t)
    assert one.modes[0].support == every.modes[0].support
    assert len(one.hypotheses) == len(every.hypotheses) == FACE_ON.particles  # max_modes cuts modes only


def test_a_warm_start_gives_the_twins_one_particle_each_for_at_most_half_the_particles(server):
    view = render(server)
    scene = backproject(view.depth_mm.astype(np.float32) / 1000, view.mask, CAMERA)
    R, t = box_pose()
    twins = tuple((R, t + np.array([dx, 0.0, 0.0])) for dx in (0.05, 0.10, 0.15, 0.20))
    # At t_start = t_min the particles stay where they start: 3 at the pose, one at each of 2 twins.
    request = EstimationRequest(scene, server.objects[BOX].cloud, EngineParams(particles=5, steps=1, seed=0),
                                warm_start=WarmStart(R, t, start_time=1e-5, steps=1, others=twins))
    raw = copy.copy(server.estimator)  # the same model and tables, without ICP: the starts themselves
    raw.refine = None
    (result,) = raw.estimate_batch([request])
    shifts = sorted(round(float(h.t[0] - t[0]), 2) for h in result.hypotheses)
    assert shifts == [0.0, 0.0, 0.0, 0.05, 0.1]


def test_warm_starts_put_particles_around_the_indistinguishable_modes_too(server, client, monkeypatch):
    # Two frames tracked, the responses cut to one mode: the second frame starts around the first
    # mode and the modes indistinguishable from it, which the first response left out.
    seen = []
    run = server.estimator.estimate_batch

    def recording(requests):
        results = run(requests)
        seen.append((requests, results))
        return results

    monkeypatch.setattr(server.estimator, "estimate_batch", recording)
    view = face_on(server)
    params = dataclasses.replace(FACE_ON, max_modes=1)
    frames = [frame_of(view, params=params, request_id=f"f{k}") for k in range(2)]
    results = list(client.stream(frames, TrackingOptions()))
    assert [r.objects[0].tracking for r in results] == ["initialised", "tracked"]
    assert results[1].objects[0].modes[0].hypothesis_rank == 1
    assert len(results[0].objects[0].modes) == 1 and tuple(results[0].objects[0].modes[0].indistinguishable_from) == ()
    (_, (first,)), ((warm,), (tracked,)) = seen
    twins = [first.modes[j].hypothesis for j in first.modes[0].indistinguishable_from]
    assert twins and warm.warm_start is not None
    # The warm start builds the twins of its first modes too, so the track keeps them alive.
    assert any(h.twin_of is not None for h in tracked.hypotheses) or any(
        m.indistinguishable_from for m in tracked.modes[:1])
    assert len(warm.warm_start.others) == len(twins)
    for (R, t), h in zip(warm.warm_start.others, twins):
        np.testing.assert_array_equal(R, h.R)
        np.testing.assert_array_equal(t, h.t)


def test_a_camera_change_mid_stream_resets_the_tracks_and_the_frame_is_answered(server):
    first = frame_of(render(server), params=PARAMS, request_id="a")
    k = first.intrinsics
    moved = Intrinsics(k.fx * 1.01, k.fy, k.cx, k.cy, k.width, k.height)
    frames = [first, frame_of(render(server), params=PARAMS, request_id="b"),
              Frame(first.depth, first.depth_unit, moved, first.objects, PARAMS, request_id="c"),
              frame_of(render(server), params=PARAMS, request_id="d")]
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        results = list(c.stream(frames, TrackingOptions()))
    assert [r.request_id for r in results] == ["a", "b", "c", "d"]
    assert all(r.ok and r.objects[0].ok for r in results)
    # The camera changed at c, and changed back at d: both restart every track.
    assert [r.objects[0].tracking for r in results] == ["initialised", "tracked", "reset", "reset"]
    assert len(results[2].objects[0].hypotheses) == PARAMS.particles  # a full search


def test_an_object_that_leaves_the_stream_starts_again_when_it_returns(server):
    depth, masks = two_objects(server)
    both = [ObjectQuery(BOX, masks[BOX]), ObjectQuery(CYLINDER, masks[CYLINDER])]
    frames = [Frame(depth, "mm", INTRINSICS, objects, PARAMS, request_id=str(k))
              for k, objects in enumerate([both, both[:1], both])]
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        results = list(c.stream(frames, TrackingOptions()))
    states = [[o.tracking for o in r.objects] for r in results]
    assert states == [["initialised", "initialised"], ["tracked"], ["tracked", "initialised"]]


def test_the_server_config_takes_the_tolerances():
    config = ServerConfig(mode_residual=0.05, default_max_modes=3)
    assert config.modes.residual == 0.05 and config.default_max_modes == 3
    with pytest.raises(ConfigError, match="default_max_modes"):
        ServerConfig(default_max_modes=-1)


# -------------------------------------------------------------------------- near-symmetries (revision 7)


def test_list_objects_says_each_objects_near_symmetries_in_metres(server, client):
    objects = {o.object_id: o for o in client.list_objects()}
    box, cylinder = objects[BOX].near_symmetries, objects[CYLINDER].near_symmetries
    assert box is not None and cylinder is not None
    # A cuboid's three half turns, no free axis; a cylinder's axis (z) and its turn end over end.
    assert len(box.turns) == 3 and box.free_axis is None
    for T in box.turns:
        assert abs(np.trace(T[:3, :3]) + 1.0) < 1e-6  # a half turn
    assert cylinder.free_axis is not None and abs(abs(cylinder.free_axis.direction[2]) - 1.0) < 1e-6
    assert len(cylinder.turns) == 1
    assert box.tolerance == pytest.approx(0.002) and all(d <= box.tolerance for d in box.displacement)
    # The same as the server holds.
    np.testing.assert_allclose(box.turns, server.objects[BOX].near.turns, atol=1e-12)


def test_every_mode_of_a_can_says_its_free_axis_and_a_box_none(server, client):
    depth, masks = two_objects(server)
    frame = Frame(depth=depth, depth_unit="mm", intrinsics=INTRINSICS,
                  objects=[ObjectQuery(BOX, masks[BOX]), ObjectQuery(CYLINDER, masks[CYLINDER])], params=PARAMS)
    box, cylinder = client.estimate(frame).objects
    assert box.modes and all(m.free_axis is None for m in box.modes)
    axis = server.objects[CYLINDER].near.free_axis
    assert cylinder.modes
    for m in cylinder.modes:
        np.testing.assert_allclose(m.free_axis.direction, axis.direction, atol=1e-12)
        np.testing.assert_allclose(m.free_axis.point, axis.point, atol=1e-12)


def test_max_modes_says_how_many_indistinguishable_modes_it_left_out(server, client):
    # A set of two or more is made sure of by tolerances that flag every twin found.
    loose = dataclasses.replace(server.config, mode_residual=10.0, mode_violation=10.0)
    server.estimator.modes = loose.modes
    try:
        every = client.estimate(frame_of(render(server), params=PARAMS)).objects[0].modes
        first = [m for m in every if m.rank == 1][0]
        assert first.indistinguishable_from, "the box's first mode has no twin among the modes"
        cut = client.estimate(frame_of(render(server), params=dataclasses.replace(PARAMS, max_modes=1)))
        kept = cut.objects[0].modes
    finally:
        server.estimator.modes = server.config.modes
    assert len(kept) == 1 and kept[0].indistinguishable_from == ()
    assert kept[0].indistinguishable_left_out == len(first.indistinguishable_from)
    assert first.indistinguishable_left_out == 0


def test_a_degenerate_mesh_loads_with_no_near_symmetries_and_a_log_line_naming_it(make_server, base_config,
                                                                               tmp_path, caplog):
    folder = tmp_path / "objects"
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    save_models(folder, [
        make_object(1, "box", box.vertices, box.faces),
        # Three collinear points: a mesh without area.
        make_object(2, "needle", np.array([[0.0, 0, 0], [0.05, 0, 0], [0.1, 0, 0]]), np.array([[0, 1, 2]])),
        make_object(3, "sheet", np.array([[0.0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0]]),
                    np.array([[0, 1, 2], [0, 2, 3]])),
    ])
    try:
        server = make_server(objects=str(folder), start=False)
    except ConfigError as e:  # a mesh the cloud sampler cannot read is refused naming it, not a crash
        assert "object 2" in str(e)
        return
    assert server.objects[2].near.count == 0 and "object 2 (needle)" in caplog.text
    assert server.objects[1].near.count == 3
