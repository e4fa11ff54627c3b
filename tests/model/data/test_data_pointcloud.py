"""Camera intrinsics, back-projection with fx and fy, fixed-size sampling."""
import numpy as np
import pytest

from model.data.pointcloud import CameraIntrinsics, backproject, sample_points


def test_linemod_intrinsics_and_K():
    cam = CameraIntrinsics.linemod()
    assert (cam.width, cam.height) == (640, 480)
    np.testing.assert_array_equal(cam.K, [[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    assert CameraIntrinsics.from_K(cam.K.reshape(-1).tolist(), 640, 480) == cam


@pytest.mark.parametrize("bad", [[1, 0, 0, 0, 1, 0, 0, 0], [500, 1, 320, 0, 500, 240, 0, 0, 1]])
def test_from_K_rejects_bad_matrices(bad):
    with pytest.raises(ValueError, match="cam_K"):
        CameraIntrinsics.from_K(bad, 640, 480)


def test_intrinsics_validate_fields():
    with pytest.raises(ValueError, match="fy"):
        CameraIntrinsics(500, 0, 1, 1, 4, 4)
    with pytest.raises(ValueError, match="width"):
        CameraIntrinsics(500, 500, 1, 1, 0, 4)


def test_backproject_uses_fx_and_fy_and_skips_missing_depth():
    cam = CameraIntrinsics(fx=400.0, fy=800.0, cx=2.0, cy=1.0, width=5, height=4)
    depth = np.full((4, 5), 2.0)
    depth[0, 0] = 0.0  # no measurement: must not appear
    mask = np.ones((4, 5), dtype=bool)
    mask[3, 4] = False
    points = backproject(depth, mask, cam)
    assert points.shape == (18, 3)
    rows, cols = np.nonzero(mask & (depth > 0))
    np.testing.assert_allclose(points[:, 0], (cols - 2.0) * 2.0 / 400.0)
    np.testing.assert_allclose(points[:, 1], (rows - 1.0) * 2.0 / 800.0)
    np.testing.assert_allclose(points[:, 2], 2.0)
    # A projected point lands back on its pixel.
    uv = points @ cam.K.T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], np.stack([cols, rows], 1), atol=1e-12)


def test_backproject_rejects_mismatched_shapes():
    cam = CameraIntrinsics(500, 500, 2, 2, 5, 4)
    with pytest.raises(ValueError, match="depth shape"):
        backproject(np.ones((5, 4)), np.ones((5, 4), bool), cam)
    with pytest.raises(ValueError, match="mask must be bool"):
        backproject(np.ones((4, 5)), np.ones((4, 5)), cam)


def test_sample_points_without_replacement_and_padding():
    rng = np.random.default_rng(0)
    points = np.arange(30, dtype=float).reshape(10, 3)
    sub = sample_points(points, 6, rng)
    assert sub.shape == (6, 3) and len(np.unique(sub[:, 0])) == 6
    padded = sample_points(points, 25, rng)
    assert padded.shape == (25, 3)
    assert set(padded[:, 0]) == set(points[:, 0])  # every point kept, the rest repeats
    with pytest.raises(ValueError, match="zero points"):
        sample_points(np.zeros((0, 3)), 4, rng)
