"""Lost tracks: the rule (server.tracking.is_lost), and a stream of the shipped model whose
object jumps and turns between frames."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from client import InferenceParams, PoseClient, TrackingOptions
from model.data.pointcloud import CameraIntrinsics
from model.inference.types import EstimationResult, Hypothesis, PoseMode
from server.app import PoseServer
from server.settings import ServerConfig
from particlepose.bench.frames import moving_sequence, pose_errors, render_view, view_frame
from server.tracking import Track, is_lost

ROOT = Path(__file__).resolve().parents[2]
CAMERA = CameraIntrinsics.linemod()
OBJECT = 2


def hypothesis(fit: float, score: float) -> Hypothesis:
    return Hypothesis(np.eye(3), np.zeros(3), score_key=score, score_norm=1.0, latent_distance=0.01, rank_key=score,
                      rank=1, particle=0, fit_residual=fit)


def result(fit: float, score: float, whole_cloud_fit: float | None = None) -> EstimationResult:
    h = hypothesis(fit, score)
    return EstimationResult([h], "joint", "denoising_error", 0, 0.0, modes=[PoseMode(h, 1, ())],
                            whole_cloud_fit=fit if whole_cloud_fit is None else whole_cloud_fit)


@pytest.mark.parametrize(("fit", "score", "score_ratio", "fit_ratio", "lost"), [
    (0.0029, 9.0, math.inf, 1.5, False),  # a score 9× the search's: the default ignores it
    (0.0031, 1.0, math.inf, 1.5, True),  # fits worse than 1.5× the search's 2 mm
    (0.0029, 9.0, 3.0, 1.5, True),  # a score ratio asked for
    (0.1, 1.0, math.inf, math.inf, False),  # both rules off
])
def test_a_warm_start_is_lost_when_it_fits_worse_than_the_ratio_or_scores_worse_when_asked(
        fit, score, score_ratio, fit_ratio, lost):
    track = Track.of(result(0.002, 1.0), CAMERA)
    assert is_lost(result(fit, score), track, score_ratio, fit_ratio) is lost


def test_the_fit_is_compared_on_whole_clouds_whatever_a_second_look_left_out():
    # The search's second look dropped background: 2 mm on the points it kept, 3.5 mm on the whole
    # cloud. A warm start (no second look) that fits the whole cloud as well is not lost.
    search = result(0.002, 1.0, whole_cloud_fit=0.0035)
    track = Track.of(search, CAMERA)
    assert (track.reference_score, track.reference_fit) == (1.0, 0.0035)
    assert not is_lost(result(0.0036, 1.0), track, math.inf, 1.5)
    assert is_lost(result(0.006, 1.0), track, math.inf, 1.5)
    # A warm start carries the yardsticks of the track it continued on.
    assert Track.of(result(0.0036, 1.0), CAMERA, continued=track).reference_fit == 0.0035


@pytest.fixture(scope="module")
def shipped_server(base_config):
    config = dataclasses.replace(
        base_config, checkpoint=str(ROOT / "assets" / "model" / "default.safetensors"),
        objects=str(ROOT / "assets" / "objects"), latent_cache=True, second_look=True,
        default_particles=ServerConfig.default_particles, default_steps=ServerConfig.default_steps)
    server = PoseServer(config)
    server.start()
    assert server.ready.wait(120)
    yield server
    server.stop(grace=0)


def jump_sequence(server: PoseServer):
    """Four views of the object: two a few millimetres apart, then 25 cm across the image and
    turned by 120°, then a few millimetres on."""
    R = Rotation.from_euler("xyz", [30, -20, 40], degrees=True).as_matrix()
    turn = Rotation.from_rotvec(np.radians(120) * np.array([1.0, 1.0, 0.0]) / math.sqrt(2)).as_matrix()
    poses = [(R, [-0.12, 0.0, 0.6]), (R, [-0.115, 0.0, 0.6]), (turn @ R, [0.13, 0.02, 0.6]),
             (turn @ R, [0.135, 0.02, 0.6])]
    obj = server.objects[OBJECT].model
    views = [render_view(obj, R, np.array(t), CAMERA) for R, t in poses]
    return obj, views, [view_frame(v, OBJECT, CAMERA, InferenceParams(seed=3), str(k)) for k, v in enumerate(views)]


def test_a_tracked_object_that_jumps_and_turns_is_right_in_every_frame(shipped_server):
    # The warm start follows the jump itself. Served with two threads (2026-12-21, AMD EPYC), the
    # warm start of frame 1 slipped to a pose 51 mm off that fitted the depth 2× worse than the
    # first search's, and the fit rule searched again; with this test's one thread it does not
    # slip. Either way every frame must come out right.
    obj, views, frames = jump_sequence(shipped_server)
    with PoseClient(f"127.0.0.1:{shipped_server.port}", timeout=120) as client:
        answers = [r.objects[0] for r in client.stream(frames, TrackingOptions())]
    assert answers[0].tracking == "initialised"
    assert {a.tracking for a in answers[1:]} <= {"tracked", "recovered"}
    for a, v in zip(answers, views):
        assert pose_errors(obj, a.best.R, a.best.t, v.R, v.t).correct


def test_a_rendered_sequence_with_jumps_moves_smoothly_between_them(shipped_server):
    obj = shipped_server.objects[OBJECT].model
    views = moving_sequence(obj, 7, CAMERA, np.random.default_rng(0), 0.005, 3.0, jump_every=3)

    def turn_deg(a, b) -> float:
        return float(np.degrees(np.arccos(np.clip((np.trace(a.R.T @ b.R) - 1) / 2, -1, 1))))

    steps = [(turn_deg(a, b), np.linalg.norm(b.t - a.t)) for a, b in zip(views, views[1:])]
    # Frames 3 and 6 are put down elsewhere; between them the object moves 5 mm and turns 3°.
    for k, (turn, shift) in enumerate(steps, start=1):
        if k % 3 == 0:
            assert turn > 10 or shift > 0.01
        else:
            assert turn == pytest.approx(3.0, abs=0.01) and shift == pytest.approx(0.005, abs=1e-6)
    assert all(v.mask.any() for v in views)
