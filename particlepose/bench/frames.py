"""Rendered test frames for the demo and the tracking benchmark: one bundled object, posed in
front of a Linemod camera, as a sensor would see it (uint16 millimetre depth and its mask)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from client import Frame, InferenceParams, Intrinsics, ObjectQuery
from model.data.depth_render import PosedMesh, render
from model.data.objects import ObjectModel
from model.data.pointcloud import CameraIntrinsics
from model.evaluation.pose_errors import pose_error


@dataclass(frozen=True)
class View:
    R: np.ndarray  # (3, 3) true pose, object -> camera
    t: np.ndarray  # (3,) metres
    depth_mm: np.ndarray  # (H, W) uint16
    mask: np.ndarray  # (H, W) bool, the object's visible pixels


def render_view(obj: ObjectModel, R: np.ndarray, t: np.ndarray, intrinsics: CameraIntrinsics) -> View:
    rendering = render([PosedMesh.from_pose(obj.vertices, obj.faces, R, t)], intrinsics)
    depth_mm = np.round(rendering.depth.astype(np.float64) * 1000.0).astype(np.uint16)
    return View(R=np.asarray(R, dtype=np.float64), t=np.asarray(t, dtype=np.float64),
                depth_mm=depth_mm, mask=rendering.visible_mask(0))


def view_frame(view: View, obj_id: int, camera: CameraIntrinsics, params: InferenceParams,
               request_id: str = "") -> Frame:
    """The client frame that sends ``view`` for object ``obj_id``."""
    return Frame(depth=view.depth_mm, depth_unit="mm",
                 intrinsics=Intrinsics(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height),
                 objects=[ObjectQuery(object_id=obj_id, mask=view.mask)], params=params, request_id=request_id)


def random_pose(rng: np.random.Generator, distance_m: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """A uniformly random rotation, the object a little off the optical axis at ``distance_m``."""
    R = Rotation.random(random_state=rng).as_matrix()
    t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), distance_m])
    return R, t


def moving_sequence(obj: ObjectModel, frames: int, intrinsics: CameraIntrinsics, rng: np.random.Generator,
                    speed_m: float, spin_deg: float, jump_every: int = 0) -> list[View]:
    """``frames`` views of the object moving ``speed_m`` per frame across the image and turning
    ``spin_deg`` per frame about a fixed random axis. ``jump_every`` > 0: at every such frame the
    object is picked up and put down elsewhere (turned uniformly at random, moved by up to 5 cm
    across the image), where no warm start from its last pose need reach."""
    if jump_every < 0:
        raise ValueError(f"jump_every must be ≥ 0 frames (0: never), got {jump_every}")
    R0, t0 = random_pose(rng)
    direction = np.array([1.0, rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2)])
    velocity = speed_m * direction / np.linalg.norm(direction)
    start = t0 - velocity * (frames - 1) / 2  # centre the path on the optical axis
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    jump_R, jump_t = np.eye(3), np.zeros(3)
    views = []
    for k in range(frames):
        if jump_every > 0 and k > 0 and k % jump_every == 0:
            jump_R = Rotation.random(random_state=rng).as_matrix() @ jump_R
            jump_t = jump_t + np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
        spin = Rotation.from_rotvec(np.radians(spin_deg * k) * axis).as_matrix()
        views.append(render_view(obj, jump_R @ spin @ R0, start + k * velocity + jump_t, intrinsics))
    return views


@dataclass(frozen=True)
class PoseErrors:
    add_m: float  # ADD, or ADD-S for a symmetric object
    rotation_deg: float
    translation_m: float
    correct: bool  # ADD(-S) < 0.1 diameter


def pose_errors(obj: ObjectModel, R: np.ndarray, t: np.ndarray, R_true: np.ndarray, t_true: np.ndarray) -> PoseErrors:
    add = pose_error(R, t, R_true, t_true, obj.vertices, obj.symmetric)
    cos = np.clip((np.trace(R.T @ R_true) - 1.0) / 2.0, -1.0, 1.0)
    return PoseErrors(add_m=add, rotation_deg=float(np.degrees(np.arccos(cos))),
                      translation_m=float(np.linalg.norm(t - t_true)), correct=add < 0.1 * obj.diameter)
