import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model import se3

D = torch.float64


def random_omegas(n, seed, max_angle=np.pi):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def test_exp_matches_scipy():
    omega = random_omegas(200, 0)
    ours = se3.so3_exp(torch.tensor(omega)).numpy()
    np.testing.assert_allclose(ours, Rotation.from_rotvec(omega).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("max_angle", [1e-7, 1e-3, 1.0, np.pi - 1e-6])
def test_log_matches_scipy_and_round_trips(max_angle):
    omega = random_omegas(200, 1, max_angle)
    R = Rotation.from_rotvec(omega).as_matrix()
    ours = se3.so3_log(torch.tensor(R)).numpy()
    # At exactly π, ω and −ω are the same rotation; compare as rotations there.
    np.testing.assert_allclose(Rotation.from_rotvec(ours).as_matrix(), R, atol=1e-9)
    if max_angle < 3.0:
        np.testing.assert_allclose(ours, Rotation.from_matrix(R).as_rotvec(), atol=1e-9)
    assert np.all(np.linalg.norm(ours, axis=1) <= np.pi + 1e-9)


def test_log_at_exactly_pi():
    for axis in np.eye(3):
        R = Rotation.from_rotvec(np.pi * axis).as_matrix()
        omega = se3.so3_log(torch.tensor(R)).numpy()
        assert np.linalg.norm(omega) == pytest.approx(np.pi, abs=1e-6)
        np.testing.assert_allclose(Rotation.from_rotvec(omega).as_matrix(), R, atol=1e-6)


def test_se3_exp_log_round_trip_translation_first():
    x = torch.cat([torch.randn(50, 3, dtype=D), torch.tensor(random_omegas(50, 2, 3.0))], dim=1)
    R, t = se3.se3_exp(x)
    torch.testing.assert_close(t, x[:, :3])
    torch.testing.assert_close(se3.se3_log(R, t), x, atol=1e-9, rtol=0)


def test_compose_and_inverse_agree_with_scipy():
    r1, r2 = Rotation.random(30, random_state=3), Rotation.random(30, random_state=4)
    t1, t2 = torch.randn(30, 3, dtype=D), torch.randn(30, 3, dtype=D)
    R1, R2 = torch.tensor(r1.as_matrix()), torch.tensor(r2.as_matrix())
    R, t = se3.compose(R1, t1, R2, t2)
    np.testing.assert_allclose(R.numpy(), (r1 * r2).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(t.numpy(), r1.apply(t2.numpy()) + t1.numpy(), atol=1e-12)
    Ri, ti = se3.inverse(R1, t1)
    Re, te = se3.compose(R1, t1, Ri, ti)
    torch.testing.assert_close(Re, torch.eye(3, dtype=D).expand(30, 3, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(te, torch.zeros(30, 3, dtype=D), atol=1e-12, rtol=0)


def test_transform_points_matches_scipy():
    r = Rotation.random(4, random_state=5)
    t = torch.randn(4, 3, dtype=D)
    pts = torch.randn(4, 10, 3, dtype=D)
    out = se3.transform_points(torch.tensor(r.as_matrix()), t, pts)
    expected = np.stack([r[i].apply(pts[i].numpy()) + t[i].numpy() for i in range(4)])
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-12)


def test_random_rotation_is_uniform():
    R = se3.random_rotation(20000, torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=D).expand_as(R), atol=1e-12, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R), dtype=D))
    # Haar measure: the angle has density (1 − cos θ)/π, whose mean is π/2 + 2/π.
    angle = se3.rotation_angle(torch.eye(3, dtype=D), R)
    assert float(angle.mean()) == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.02)
    # and every column's direction is uniform on the sphere: mean ≈ 0.
    assert float(R.mean(0).abs().max()) < 0.03


def test_rotation_angle():
    R = torch.tensor(Rotation.from_rotvec([0, 0, 0.3]).as_matrix())
    assert float(se3.rotation_angle(torch.eye(3, dtype=D), R)) == pytest.approx(0.3, abs=1e-9)
