"""Unary calls over a real socket: estimation, several objects, per-object and frame errors,
information RPCs."""
from __future__ import annotations

import math

import grpc
import numpy as np
import pytest
from grpc_status import rpc_status

from client import Frame, InferenceParams, ObjectQuery, PoseClient, PoseServiceError
from client.convert import frame_to_proto
from model.inference.selection import joint_key, verified
from model.inference.verify import VerifyConfig
from service_helpers import BOX, CYLINDER, INTRINSICS, frame_of, raw_stub, render, two_objects


def test_estimate_one_object(server, client):
    view = render(server)
    result = client.estimate(frame_of(view, params=InferenceParams(particles=6, steps=4, seed=3, selection="score"),
                                      request_id="one"))
    assert result.ok and result.request_id == "one"
    (obj,) = result.objects
    assert obj.ok and obj.object_id == BOX and obj.tracking == ""
    assert obj.scene_points == int(view.mask.sum())
    assert [h.rank for h in obj.hypotheses] == [1, 2, 3, 4, 5, 6]
    # Ranked by score, weighed by the depth check (on by default).
    assert all(0.0 <= h.free_space_violation <= 1.0 for h in obj.hypotheses)
    keys = [verified(h.denoising_error, h.free_space_violation, VerifyConfig().weight) for h in obj.hypotheses]
    assert keys == sorted(keys)
    assert all(h.rank_key_kind == "denoising_error" for h in obj.hypotheses)
    np.testing.assert_allclose([h.rank_key for h in obj.hypotheses], keys, rtol=1e-6)
    assert all(h.score_norm > 0 and h.score_norm != h.denoising_error for h in obj.hypotheses)
    for h in obj.hypotheses:
        np.testing.assert_allclose(h.R @ h.R.T, np.eye(3), atol=1e-4)
        assert 0.0 < h.t[2] < 2.0 and h.latent_distance > 0
    assert result.params.particles == 6 and result.params.steps == 4 and result.params.seed == 3
    t = result.timing
    assert t.batch_requests == 1 and t.batch_particles == 6
    assert t.total_ms >= t.inference_ms > 0 and t.preprocess_ms > 0 and t.queue_ms >= 0


def test_defaults_fill_unset_params_and_seed_is_echoed(server, client):
    result = client.estimate(frame_of(render(server), params=InferenceParams()))
    assert (result.params.particles, result.params.steps, result.params.render_interval) == (4, 5, 1)
    assert result.params.selection == "joint" and result.params.seed is not None
    again = client.estimate(frame_of(render(server), params=InferenceParams(seed=result.params.seed)))
    np.testing.assert_allclose(again.objects[0].best.t, result.objects[0].best.t)


def test_joint_selection_the_default_ranks_by_three_keys_relative_to_their_best(server, client):
    result = client.estimate(frame_of(render(server), params=InferenceParams(particles=6, steps=4, seed=3)))
    hyps = result.objects[0].hypotheses
    assert result.params.selection == "joint" and all(h.rank_key_kind == "joint" for h in hyps)
    assert all(0 < h.fit_residual < 1 for h in hyps)
    both = joint_key(np.array([h.denoising_error for h in hyps]), np.array([h.latent_distance for h in hyps]),
                     np.array([h.fit_residual for h in hyps]))
    keys = verified(both, np.array([h.free_space_violation for h in hyps]), VerifyConfig().weight)
    np.testing.assert_allclose([h.rank_key for h in hyps], keys, rtol=1e-5)
    assert list(keys) == sorted(keys)


def test_latent_selection_and_hypothesis_count(server, client):
    result = client.estimate(frame_of(render(server), params=InferenceParams(
        particles=5, selection="latent", num_hypotheses=2, seed=1)))
    hyps = result.objects[0].hypotheses
    keys = [verified(h.latent_distance, h.free_space_violation, VerifyConfig().weight) for h in hyps]
    assert len(hyps) == 2 and keys[0] <= keys[1]
    assert all(h.rank_key_kind == "latent_distance" for h in hyps)
    np.testing.assert_allclose([h.rank_key for h in hyps], keys, rtol=1e-6)


def test_without_the_depth_check_hypotheses_rank_by_the_model_alone(make_server):
    server = make_server(verify=False)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        result = client.estimate(frame_of(render(server), params=InferenceParams(particles=5, steps=3, seed=2,
                                                                                 selection="score")))
    hyps = result.objects[0].hypotheses
    assert all(h.free_space_violation is None for h in hyps)
    assert [h.rank_key for h in hyps] == sorted(h.rank_key for h in hyps)
    assert all(h.rank_key == h.denoising_error for h in hyps)


def test_several_objects_in_one_frame_share_a_batch(server, client):
    depth, masks = two_objects(server)
    frame = Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, masks[BOX]), ObjectQuery(CYLINDER, masks[CYLINDER])],
                  InferenceParams(particles=4, steps=3, seed=5))
    result = client.estimate(frame)
    assert [o.object_id for o in result.objects] == [BOX, CYLINDER]
    assert all(o.ok and len(o.hypotheses) == 4 for o in result.objects)
    assert result.timing.batch_particles == 8
    # A request's result does not depend on what shared its batch.
    alone = client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(CYLINDER, masks[CYLINDER])],
                                  InferenceParams(particles=4, steps=3, seed=5)))
    np.testing.assert_allclose(alone.objects[0].best.t, result.objects[1].best.t, atol=1e-5)


def test_bad_objects_fail_alone(server, client):
    view = render(server)
    empty = np.zeros_like(view.mask)
    frame = Frame(view.depth_mm, "mm", INTRINSICS, [
        ObjectQuery(BOX, view.mask), ObjectQuery(42, view.mask), ObjectQuery(BOX, empty, instance=1),
        ObjectQuery(CYLINDER, ~view.mask & (view.depth_mm == 0)),
    ], InferenceParams(seed=1))
    ok, unknown, empty_mask, no_depth = client.estimate(frame).objects
    assert ok.ok and ok.best is not None
    assert unknown.code == grpc.StatusCode.NOT_FOUND and "no object 42" in unknown.message
    assert [v.field for v in unknown.violations] == ["objects[1].object_id"]
    assert empty_mask.code == grpc.StatusCode.INVALID_ARGUMENT and empty_mask.hypotheses == []
    assert no_depth.code == grpc.StatusCode.FAILED_PRECONDITION and "0 of the" in no_depth.message


def test_frame_errors_carry_bad_request_details_and_the_server_keeps_serving(server, client):
    view = render(server)
    bad = frame_of(view, params=InferenceParams(particles=10_000, steps=4))
    with pytest.raises(PoseServiceError) as e:
        client.estimate(bad)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert [v.field for v in e.value.violations] == ["params.particles"]

    # The same details, read by a plain gRPC client with grpcio-status.
    request = frame_to_proto(frame_of(view))
    request.depth.data = request.depth.data[:-2]
    request.intrinsics.fx = float("nan")
    stub = raw_stub(server)
    with pytest.raises(grpc.RpcError) as raw:
        stub.EstimatePose(request, timeout=10)
    status = rpc_status.from_call(raw.value)
    assert status.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and "intrinsics.fx" in status.message

    request.intrinsics.fx = INTRINSICS.fx
    with pytest.raises(grpc.RpcError) as raw:
        stub.EstimatePose(request, timeout=10)  # the truncated depth alone
    assert [v.field for v in PoseServiceError.from_rpc_error(raw.value).violations] == ["depth.data"]
    assert client.estimate(frame_of(view)).ok


def test_messages_over_the_size_limit_are_refused(make_server):
    server = make_server(max_receive_message_bytes=60_000)
    view = render(server)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=10) as c:
        # 160 × 120 float32 depth is 76.8 kB; as uint16 (38.4 kB + a PNG mask) it still fits.
        with pytest.raises(PoseServiceError) as e:
            c.estimate(Frame(view.depth_mm.astype(np.float32), "mm", INTRINSICS, [ObjectQuery(BOX, view.mask)]))
        assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert c.estimate(frame_of(view)).ok


def test_list_objects_and_server_info(server, client):
    objects = client.list_objects()
    assert [(o.object_id, o.name, o.symmetric) for o in objects] == [(BOX, "box", False), (CYLINDER, "cylinder", True)]
    box = objects[0]
    np.testing.assert_allclose(box.bbox_size, [0.06, 0.04, 0.03], atol=1e-6)
    assert box.diameter == pytest.approx(np.linalg.norm([0.06, 0.04, 0.03]), rel=1e-6)
    # A box mesh has 12 triangles: its cloud is points drawn over its surface, the model's 256.
    assert box.cloud_points == 256
    info = client.server_info()
    assert info.model_name == "tiny" and info.model_version.startswith("sha256:")
    assert info.model_config["encoder"]["latent_vectors"] == 8
    assert info.model_metadata == {"step": "0"}
    assert info.device == "cpu"
    assert info.defaults.particles == 4 and info.defaults.steps == 5 and info.defaults.selection == "joint"
    assert info.limits.max_batch_particles == 256 and info.limits.max_queue_size == 64
    assert info.tracking_defaults.start_time == pytest.approx(0.15)
    assert (info.tracking_defaults.lost_fit_ratio, info.tracking_defaults.lost_score_ratio) == (1.5, math.inf)
    assert [o.object_id for o in info.objects] == [BOX, CYLINDER]
    assert info.protocol_revision == 8 and info.preset == "default"
    assert info.defaults.render_interval == 1  # this server renders (no latent cache)


def test_a_mask_the_cleaning_empties_fails_alone_naming_the_rule(server, client):
    view = render(server)
    specks = np.zeros_like(view.mask)
    specks[::12, ::12] = True  # isolated pixels on the box, over 1.5 cm apart: no surface among them
    specks &= view.mask
    assert specks.sum() >= 2
    frame = Frame(view.depth_mm, "mm", INTRINSICS, [ObjectQuery(BOX, view.mask), ObjectQuery(BOX, specks, instance=1)],
                  InferenceParams(particles=4, steps=3, seed=1))
    ok, emptied = client.estimate(frame).objects
    assert ok.ok and ok.best is not None
    assert emptied.code == grpc.StatusCode.FAILED_PRECONDITION and emptied.hypotheses == []
    assert "'small' rule" in emptied.message and "--no-clean-masks" in emptied.message
    assert [v.field for v in emptied.violations] == ["objects[1].mask"]


def test_without_mask_cleaning_the_server_takes_the_mask_as_it_is(make_server):
    server = make_server(clean_masks=False)
    view = render(server)
    specks = np.zeros_like(view.mask)
    specks[::3, ::3] = True
    specks &= view.mask
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        (obj,) = c.estimate(frame_of(view, params=InferenceParams(particles=2, steps=2, seed=1))).objects
        assert obj.ok and obj.scene_points == int(view.mask.sum())
        (obj,) = c.estimate(Frame(view.depth_mm, "mm", INTRINSICS, [ObjectQuery(BOX, specks)],
                                  InferenceParams(particles=2, steps=2, seed=1))).objects
        assert obj.ok and obj.scene_points == int(specks.sum())


@pytest.mark.parametrize("twins, built", [(0, 0), (2, 1)])
def test_a_rendering_server_echoes_its_k_and_counts_the_renders_it_ran(make_server, twins, built):
    server = make_server(icp=f"twins={twins}")
    frame = frame_of(render(server), params=InferenceParams(particles=3, steps=6, render_interval=3, seed=1))
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        result = c.estimate(frame)
    (obj,) = result.objects
    # ⌊6/3⌋ + 1 renders over the steps and one at the ICP-refined poses; the denoising ranking's
    # draws at k > 1 move the last render. The box's twins, where built, are rendered once more.
    assert result.params.render_interval == 3
    assert obj.object_renders == result.timing.object_renders == 6 // 3 + 1 + 1 + built


def test_a_cached_server_echoes_k_0_and_no_renders_whatever_k_was_asked(make_server, tmp_path):
    server = make_server(latent_cache=True, latent_cache_directions=24, latent_cache_dir=str(tmp_path))
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        info = c.server_info()
        results = [c.estimate(frame_of(render(server), params=InferenceParams(particles=3, steps=6, render_interval=k,
                                                                             seed=1))) for k in (1, 5)]
    assert info.defaults.render_interval == 0
    for result in results:
        assert result.params.render_interval == 0
        assert result.timing.object_renders == 0 and result.objects[0].object_renders == 0
    # k played no part: the same hypotheses either way.
    assert [h.t.tolist() for h in results[0].objects[0].hypotheses] == [h.t.tolist() for h in results[1].objects[0].hypotheses]


def test_the_paper_preset_serves_the_papers_method_and_ranks_by_the_final_score_norm(make_server):
    server = make_server(preset="paper")
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        assert c.server_info().preset == "paper"
        result = c.estimate(frame_of(render(server), params=InferenceParams(particles=5, steps=6, seed=3)))
    hyps = result.objects[0].hypotheses
    assert all(h.rank_key_kind == "score_norm" and h.rank_key == h.score_norm for h in hyps)
    assert [h.score_norm for h in hyps] == sorted(h.score_norm for h in hyps)
    # No depth check and no denoising ranking in the paper's method.
    assert all(h.free_space_violation is None and h.denoising_error is None for h in hyps)
    assert server.estimator.refine is None and server.estimator.sampler.step_rule == "particle_norm"


def test_preset_settings_override_the_preset(make_server):
    server = make_server(start=False, preset="paper", refine=True, sampler="noise_scale=0.2")
    assert server.estimator.refine is not None and server.estimator.verify is None
    assert server.estimator.sampler.noise_scale == 0.2 and server.estimator.sampler.step_rule == "particle_norm"


def test_the_response_gives_the_share_of_the_cloud_the_second_look_left_out(make_server):
    from dataclasses import replace

    from scipy.ndimage import binary_dilation

    # The preset's second look, and no mask cleaning before it.
    server = make_server(second_look=None, clean_masks=False)
    view = render(server)
    run = server.estimator.estimate_once

    def at_the_true_pose(batch):
        # The untrained test model's poses are anywhere: put every estimate at the true pose.
        results = run(batch)
        for res in results:
            res.hypotheses = [replace(h, R=view.R, t=view.t) for h in res.hypotheses]
        return results

    server.estimator.estimate_once = at_the_true_pose
    depth = np.where(view.depth_mm > 0, view.depth_mm, 600).astype(np.uint16)  # a wall 60 cm away
    grown = binary_dilation(view.mask, iterations=4)  # a segmenter's grown mask takes in the wall
    wall_share = (grown & ~view.mask).sum() / grown.sum()
    params = InferenceParams(particles=4, steps=3, seed=1)
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        exact, bad = (client.estimate(Frame(depth=depth, depth_unit="mm", intrinsics=INTRINSICS,
                                            objects=[ObjectQuery(BOX, mask)], params=params)).objects[0]
                      for mask in (view.mask, grown))
    assert exact.ok and exact.second_look_dropped == 0.0  # the true pose explains the whole cloud
    assert bad.ok and bad.second_look_dropped == pytest.approx(wall_share, abs=0.02)
