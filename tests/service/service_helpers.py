"""Constants and helpers shared by the service tests (fixtures live in conftest.py)."""
from __future__ import annotations

import numpy as np

import grpc

from client import Frame, InferenceParams, Intrinsics, ObjectQuery
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from model.data.depth_render import PosedMesh
from model.data.depth_render import render as render_meshes
from model.data.pointcloud import CameraIntrinsics
from server.synthetic import View, render_view

CAMERA = CameraIntrinsics(fx=150.0, fy=150.0, cx=80.0, cy=60.0, width=160, height=120)
INTRINSICS = Intrinsics(CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, CAMERA.width, CAMERA.height)
BOX, CYLINDER = 1, 2


def raw_stub(server) -> pb_grpc.PoseEstimatorStub:
    """A plain generated stub, for what the typed client does not expose (futures, cancel)."""
    return pb_grpc.PoseEstimatorStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))


def box_pose(shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    angle = np.radians(30.0)
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    R = R @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.5), -np.sin(0.5)], [0.0, np.sin(0.5), np.cos(0.5)]])
    return R, np.array([shift, 0.0, 0.35])


def render(server_or_objects, obj_id: int = BOX, shift: float = 0.0) -> View:
    objects = server_or_objects.objects if hasattr(server_or_objects, "objects") else server_or_objects
    return render_view(objects[obj_id].model, *box_pose(shift), CAMERA)


def frame_of(view: View, obj_id: int = BOX, params: InferenceParams = InferenceParams(seed=1),
             request_id: str = "r", **kwargs) -> Frame:
    return Frame(depth=view.depth_mm, depth_unit="mm", intrinsics=INTRINSICS,
                 objects=[ObjectQuery(obj_id, view.mask)], params=params, request_id=request_id, **kwargs)


def two_objects(server) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Depth (uint16 mm) of the box and the cylinder side by side, and each one's visible mask."""
    R, _ = box_pose()
    placed = [(BOX, np.array([-0.035, 0.0, 0.35])), (CYLINDER, np.array([0.035, 0.0, 0.35]))]
    meshes = [PosedMesh.from_pose(server.objects[i].model.vertices, server.objects[i].model.faces, R, t)
              for i, t in placed]
    rendering = render_meshes(meshes, CAMERA)
    depth = np.round(rendering.depth.astype(np.float64) * 1000).astype(np.uint16)
    return depth, {obj_id: rendering.visible_mask(k) for k, (obj_id, _) in enumerate(placed)}
