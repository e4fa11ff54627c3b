"""The classical registration baseline (model.evaluation.classical): FPFH + RANSAC + ICP."""
import json
import sys

import numpy as np
import pytest

from particlepose.commands import main as cli
from model.inference.clean import CleanConfig, observed_cloud
from model.data.depth_render import Plane, PosedMesh, render
from model.data.generate import DEFAULT_OBJECTS
from model.data.objects import load_models
from model.data.pointcloud import CameraIntrinsics
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.evaluation import classical
from model.evaluation.pose_errors import pose_error
from model.se3 import so3_exp

K = CameraIntrinsics.linemod()


def rotation(v) -> np.ndarray:
    import torch

    return so3_exp(torch.tensor([v], dtype=torch.float64))[0].numpy()


@pytest.fixture(scope="module")
def models():
    return load_models(DEFAULT_OBJECTS, obj_ids=[1, 2])  # the duck and the teddy: asymmetric


def observed(model, R: np.ndarray, t: np.ndarray, seed: int = 0) -> np.ndarray:
    """The cleaned cloud the learned model would get: the object rendered at (R, t) on a table
    behind it, 1 mm of depth noise, its visible mask cleaned (model.inference.clean)."""
    # The table touches the object's far side, facing the camera (tilted a little).
    normal = np.array([0.0, -0.3, -1.0]) / np.linalg.norm([0.0, -0.3, -1.0])
    far = (model.vertices @ R.T + t) @ normal
    table = Plane(normal, normal * far.min(), 2.0)
    rendering = render([PosedMesh.from_pose(model.vertices, model.faces, R, t)], K, plane=table)
    depth = rendering.depth.astype(np.float64)
    noise = np.random.default_rng(seed).normal(0.0, 0.001, depth.shape)
    depth = np.where(depth > 0, depth + noise, 0.0)
    return observed_cloud(depth, rendering.visible_mask(0), K, model.diameter, CleanConfig())


POSES = [(1, [0.4, -1.1, 0.3], [0.02, -0.03, 0.75]), (2, [2.2, 0.5, -0.9], [-0.05, 0.04, 0.9])]


@pytest.mark.parametrize("obj_id, rotvec, t", POSES)
def test_a_known_pose_of_a_bundled_object_is_recovered(models, obj_id, rotvec, t):
    pytest.importorskip("open3d")
    model = models[obj_id]
    R, t = rotation(rotvec), np.array(t)
    cloud = observed(model, R, t)
    assert len(cloud) > 1000
    estimator = classical.ClassicalEstimator()
    obj = ObjectCloud.of(model, estimator.config.cloud.object_points)
    request = EstimationRequest(cloud, obj, InferenceParams(particles=1, selection="score"))
    result = estimator.estimate(request)
    assert len(result.hypotheses) == 1
    best = result.best
    error = pose_error(best.R, best.t, R, t, model.vertices, model.symmetric) / model.diameter
    assert error < 0.1
    assert best.fit_residual < 0.005  # 1 mm noise: the observed points lie on the posed model
    assert best.score_key == best.fit_residual == best.rank_key
    assert {"features", "ransac", "icp"} <= result.stage_seconds.keys()
    # The seed makes RANSAC repeat: the same request gets the same pose (to the last bits of
    # Open3D's threaded sums in the normals and ICP).
    again = classical.ClassicalEstimator().estimate(request).best
    np.testing.assert_allclose(again.R, best.R, atol=1e-9)
    np.testing.assert_allclose(again.t, best.t, atol=1e-9)


def test_evaluate_runs_the_baseline_as_it_runs_the_model(dataset, tmp_path):
    pytest.importorskip("open3d")
    out = tmp_path / "out"
    assert cli(["evaluate", "--method", "classical", "--data", str(dataset), "--out", str(out), "--limit", "2"]) == 0
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(rows) == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["targets"] == 2 and summary["settings"]["method"] == "classical"
    assert summary["seconds_per_target"] > 0
    assert {"ar", "ar_vsd", "ar_mssd", "ar_mspd"} <= summary["bop19"].keys()
    rules = summary["rules"]
    assert len({rules[r]["pooled"]["acc"] for r in rules}) == 1  # one pose per target: every rule picks it


def test_without_open3d_the_error_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "open3d", None)  # `import open3d` now raises ImportError
    with pytest.raises(ImportError, match=r"pip install \.\[baseline\]"):
        classical.ClassicalEstimator()
    assert cli(["evaluate", "--method", "classical", "--data", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "pip install .[baseline]" in capsys.readouterr().err


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="voxel"):
        classical.ClassicalConfig(voxel=0.0)
    with pytest.raises(ValueError, match="edge_length"):
        classical.ClassicalConfig(edge_length=1.5)
