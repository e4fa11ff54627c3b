"""The depth-sensor model: each effect alone, and reproducibility."""
import numpy as np
import pytest

from model.data.pointcloud import CameraIntrinsics
from model.data.sensor import SensorNoise, apply_sensor_noise

CAM = CameraIntrinsics(500.0, 500.0, 63.5, 47.5, 128, 96)
OFF = dict(sigma_base_m=0.0, sigma_quadratic_per_m=0.0, disparity_steps_per_px=0, edge_dropout=0.0,
           grazing_cos=0.0, random_dropout=0.0, min_range_m=0.0)


def facing_normals():
    normals = np.zeros((CAM.height, CAM.width, 3))
    normals[..., 2] = -1.0
    return normals


def test_everything_off_returns_the_clean_depth():
    depth = np.random.default_rng(0).uniform(0.5, 2.0, (CAM.height, CAM.width))
    out = apply_sensor_noise(depth, facing_normals(), CAM, SensorNoise(**OFF), np.random.default_rng(0))
    np.testing.assert_allclose(out, depth, rtol=1e-7)


def test_axial_noise_grows_with_depth():
    noise = SensorNoise(**{**OFF, "sigma_base_m": 0.0012, "sigma_quadratic_per_m": 0.0019})
    rng = np.random.default_rng(1)
    for z in (0.6, 1.5):
        out = apply_sensor_noise(np.full((CAM.height, CAM.width), z), None, CAM, noise, rng)
        assert np.std(out - z) == pytest.approx(noise.sigma(z), rel=0.05)
        assert abs(np.mean(out - z)) < 3 * noise.sigma(z) / np.sqrt(out.size) + 1e-6


def test_disparity_quantisation_steps_grow_with_depth_squared():
    noise = SensorNoise(**{**OFF, "disparity_steps_per_px": 8, "baseline_m": 0.075})
    depth = np.linspace(0.6, 1.2, CAM.width)[None].repeat(CAM.height, 0)
    out = apply_sensor_noise(depth, None, CAM, noise, np.random.default_rng(0))
    levels = CAM.fx * 0.075 * 8 / out[0]
    np.testing.assert_allclose(levels, np.round(levels), atol=1e-3)  # on the disparity grid
    step_at_1m = 1.0 ** 2 / (CAM.fx * 0.075 * 8)
    assert np.abs(out - depth).max() <= step_at_1m * 1.2 ** 2 / 2 + 1e-6


def test_edge_dropout_only_beside_depth_jumps():
    depth = np.full((CAM.height, CAM.width), 1.0)
    depth[:, 64:] = 1.5
    depth[40:50, 10:20] = 0.0  # a hole: its border is an edge too
    noise = SensorNoise(**{**OFF, "edge_dropout": 1.0, "edge_jump_m": 0.02})
    out = apply_sensor_noise(depth, None, CAM, noise, np.random.default_rng(0))
    lost = (out == 0) & (depth > 0)
    assert lost[:, 63:65].all() and lost[39, 10:20].all()
    lost[:, 63:65] = False
    lost[39:51, 9:21] = False
    assert not lost.any()


def test_grazing_incidence_and_range_drop_pixels():
    normals = facing_normals()
    normals[:, :10] = [1.0, 0.0, 0.0]  # surface seen edge-on
    depth = np.full((CAM.height, CAM.width), 1.0)
    depth[:5] = 0.3  # closer than the working range
    noise = SensorNoise(**{**OFF, "grazing_cos": 0.15, "min_range_m": 0.4})
    out = apply_sensor_noise(depth, normals, CAM, noise, np.random.default_rng(0))
    assert (out[:, :10] == 0).all() and (out[:5] == 0).all()
    assert (out[5:, 10:] == 1.0).all()


def test_seeded_and_validated():
    depth = np.full((CAM.height, CAM.width), 0.9)
    a = apply_sensor_noise(depth, facing_normals(), CAM, SensorNoise(), np.random.default_rng(7))
    b = apply_sensor_noise(depth, facing_normals(), CAM, SensorNoise(), np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert 0 < (a == 0).mean() < 0.05  # some random dropout, not much
    with pytest.raises(ValueError, match="edge_dropout"):
        SensorNoise(edge_dropout=1.5)
    with pytest.raises(ValueError, match="depth shape"):
        apply_sensor_noise(np.ones((3, 3)), None, CAM, SensorNoise(), np.random.default_rng(0))
