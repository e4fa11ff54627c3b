import numpy as np
import torch
import trimesh

from model.inference.render import facing_cosine, partial_render, training_threshold
from model.se3 import so3_exp


def as_set(points):
    return {tuple(np.round(p, 6)) for p in points.reshape(-1, 3).tolist()}


def test_sphere_keeps_exactly_the_cap_seen_from_the_camera():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    pts = torch.tensor(sphere.vertices, dtype=torch.float64)
    normals = pts / pts.norm(dim=1, keepdim=True)
    d = 0.5
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0.0, 0.0, d]], dtype=torch.float64)
    out = partial_render(pts, normals, R, t, n_out=len(pts))
    # Analytic: the point at angle φ from the sphere's camera-facing pole is visible
    # iff cos φ ≥ r/d (the tangent cone from the camera).
    cos_phi = -normals[:, 2]
    expected = (pts + t)[cos_phi >= 0.1 / d]
    assert as_set(out[0].numpy()) == as_set(expected.numpy())
    assert 0 < len(expected) < len(pts) / 2  # a cap smaller than a hemisphere (perspective)


def test_cube_keeps_only_the_camera_facing_face():
    box = trimesh.creation.box((0.1, 0.1, 0.1)).subdivide().subdivide()
    pts = torch.tensor(box.triangles_center)
    normals = torch.tensor(box.face_normals)
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0.0, 0.0, 0.6]], dtype=torch.float64)
    out = partial_render(pts, normals, R, t, n_out=len(pts))
    expected = (pts + t)[normals[:, 2] < -0.5]
    assert as_set(out[0].numpy()) == as_set(expected.numpy())
    # Turned 45° about y, two faces face the camera.
    R45 = so3_exp(torch.tensor([[0.0, np.pi / 4, 0.0]], dtype=torch.float64))
    out45 = partial_render(pts, normals, R45, t, n_out=len(pts))
    posed_normals = normals @ R45[0].T
    posed = pts @ R45[0].T + t
    cos = (posed * posed_normals).sum(1) / posed.norm(dim=1)
    assert as_set(out45[0].numpy()) == as_set(posed[cos <= 0].numpy())
    assert len(as_set(out45[0].numpy())) > len(expected)


def test_camera_position_moves_the_visible_set():
    box = trimesh.creation.box((0.1, 0.1, 0.1)).subdivide()
    pts, normals = torch.tensor(box.triangles_center), torch.tensor(box.face_normals)
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64)
    # A camera on +x sees the +x face only.
    out = partial_render(pts, normals, R, t, n_out=len(pts), camera=torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    assert as_set(out[0].numpy()) == as_set(pts[normals[:, 0] > 0.5].numpy())


def test_threshold_and_fixed_count():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    pts = torch.tensor(sphere.vertices, dtype=torch.float32)
    normals = pts / pts.norm(dim=1, keepdim=True)
    R = torch.eye(3).expand(3, 3, 3)
    t = torch.tensor([[0.0, 0.0, 10.0]]).expand(3, 3)
    out = partial_render(pts, normals, R, t, n_out=100, threshold=torch.tensor([0.0, 0.9, 2.0]))
    assert out.shape == (3, 100, 3)
    _, cos = facing_cosine(pts, normals, R[:1], t[:1])
    assert 0 < int((cos <= -0.9).sum()) < 100
    assert len(as_set(out[1].numpy())) == int((cos <= -0.9).sum())
    # Nothing passes a threshold of 2: the single most camera-facing point stands in.
    assert len(as_set(out[2].numpy())) == 1
    assert float(out[2, 0, 2]) == float(out[2].min(0).values[2])


def test_training_threshold_is_per_sample_and_clipped():
    eps = training_threshold(5000, std=0.1, clip=0.3, generator=torch.Generator().manual_seed(0))
    assert eps.shape == (5000,)
    assert float(eps.abs().max()) <= 0.3 + 1e-6
    assert 0.09 < float(eps.std()) < 0.11
