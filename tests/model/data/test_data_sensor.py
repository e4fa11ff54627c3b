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


# ---------------------------------------------------------------------- the three families

from model.data.sensor import (  # noqa: E402
    SENSOR_KINDS, ActiveStereo, StructuredLight, TimeOfFlight, apply_sensor, projector_shadow, random_sensor,
)


def step_scene():
    """A foreground slab at 0.6 m over the left half, a wall at 1.0 m on the right."""
    depth = np.full((CAM.height, CAM.width), 1.0)
    depth[:, :64] = 0.6
    return depth


def test_the_projector_shadow_lies_beside_the_edge_and_is_as_wide_as_the_geometry_says():
    depth = step_scene()[:, ::-1]  # the slab on the right, on the projector's side
    baseline = 0.075
    shadow = projector_shadow(depth, CAM.fx * baseline)
    width = CAM.fx * baseline * (1 / 0.6 - 1 / 1.0)  # 25 px
    cols = np.flatnonzero(shadow.any(axis=0))
    assert cols.max() == 63 and abs(len(cols) - width) <= 1  # on the wall beside the edge only
    assert not projector_shadow(step_scene(), CAM.fx * baseline).any()  # the projector sees behind this edge
    assert not projector_shadow(np.full_like(depth, 0.8), CAM.fx * baseline).any()


def test_stereo_fattens_the_foreground_over_its_edge_and_leaves_flying_pixels():
    depth = step_scene()
    quiet = ActiveStereo(subpixel=0.0, hole_fraction=0.0, fatten_px=2, flying=0.0)
    out = apply_sensor(depth, None, CAM, quiet, np.random.default_rng(0))
    np.testing.assert_allclose(out[:, 64:66], 0.6, atol=1e-6)  # two columns of the wall now read 0.6
    np.testing.assert_allclose(out[:, 67:], 1.0, atol=1e-6)
    flying = apply_sensor(depth, None, CAM, ActiveStereo(subpixel=0.0, hole_fraction=0.0, fatten_px=0, flying=1.0),
                          np.random.default_rng(0))
    edge = flying[:, 63:65]
    assert ((edge > 0.61) & (edge < 0.99)).mean() > 0.9


def test_stereo_noise_is_spatially_correlated_and_grows_with_depth_squared():
    s = ActiveStereo(hole_fraction=0.0, fatten_px=0, flying=0.0)
    for z in (0.5, 1.0):
        out = apply_sensor(np.full((CAM.height, CAM.width), z), None, CAM, s, np.random.default_rng(1))
        error = out - z
        assert np.std(error) == pytest.approx(s.subpixel * z ** 2 / (CAM.fx * s.baseline_m), rel=0.3)
        # Neighbours share most of their error (speckle), unlike white noise.
        assert np.corrcoef(error[:, :-1].ravel(), error[:, 1:].ravel())[0, 1] > 0.4


def test_time_of_flight_multipath_pushes_a_concave_corner_back_and_leaves_a_flat_wall():
    quiet = TimeOfFlight(sigma_base_m=0.0, sigma_relative=0.0, flying=0.0, random_dropout=0.0, grazing_cos=0.0)
    flat = np.full((CAM.height, CAM.width), 1.0)
    np.testing.assert_allclose(apply_sensor(flat, None, CAM, quiet, np.random.default_rng(0)), 1.0, atol=1e-6)
    # A V-shaped trough whose bottom (the concave corner) is at column 64.
    corner = 1.0 + 0.004 * (64 - np.abs(np.arange(CAM.width) - 64))[None].repeat(CAM.height, 0) * 0.25
    out = apply_sensor(corner, None, CAM, quiet, np.random.default_rng(0))
    bias = out - corner
    assert bias[:, 64].mean() > 0.002 and bias[:, 64].mean() > 5 * np.abs(bias[:, 10]).mean()
    assert bias.max() <= quiet.multipath_max_m + 1e-6


def test_random_sensors_vary_the_family_and_the_noise_level():
    rng = np.random.default_rng(0)
    drawn = [random_sensor(SENSOR_KINDS, rng) for _ in range(60)]
    assert {type(s) for s in drawn} == {StructuredLight, ActiveStereo, TimeOfFlight}
    levels = [s.subpixel for s in drawn if isinstance(s, ActiveStereo)]
    assert max(levels) > 1.5 * min(levels)
    assert all(isinstance(random_sensor(("tof",), rng), TimeOfFlight) for _ in range(5))
    with pytest.raises(ValueError, match="sensor kinds"):
        random_sensor(("lidar",), rng)


def test_every_family_keeps_most_pixels_and_stays_near_the_surface():
    depth = step_scene()
    for kind in SENSOR_KINDS:
        out = apply_sensor(depth, None, CAM, random_sensor((kind,), np.random.default_rng(2)), np.random.default_rng(3))
        assert out.dtype == np.float32 and out.shape == depth.shape
        seen = out > 0
        assert seen.mean() > 0.7, kind
        assert np.median(np.abs(out[seen] - depth[seen])) < 0.01, kind
