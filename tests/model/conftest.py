import numpy as np
import pytest
import torch
import trimesh

from model.network.config import tiny
from model.inference.estimator import PoseEstimator
from model.inference.types import ObjectCloud
from model.network.score_model import ScoreModel


@pytest.fixture
def tiny_model():
    torch.manual_seed(0)
    return ScoreModel(tiny())


@pytest.fixture
def box_object():
    """A 10×6×4 cm box as random surface samples with their face normals, object frame, metres.
    Random (not grid) samples, so nearest-neighbour sets have no ties."""
    mesh = trimesh.creation.box((0.10, 0.06, 0.04))
    points, faces = trimesh.sample.sample_surface(mesh, 600, seed=0)
    return ObjectCloud(points.astype(np.float32), mesh.face_normals[faces].astype(np.float32))


@pytest.fixture
def box_scene(box_object):
    """The box's camera-facing surface, 70 cm in front of the camera."""
    facing = box_object.normals[:, 2] < 0
    return box_object.points[facing] + np.array([0.01, -0.02, 0.7], dtype=np.float32)


@pytest.fixture
def estimator(tiny_model):
    return PoseEstimator(tiny_model)
