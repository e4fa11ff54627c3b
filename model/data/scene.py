"""Random scenes for synthetic data: a target object, clutter objects and occluders, and a camera.

Two view distributions:
- ``hemisphere``: Linemod's set-up. Objects stand upright (model Z up) on a table; the camera
  looks at the target from the upper hemisphere, at a random azimuth, elevation, distance and
  roll. The table is rendered as an analytic disc.
- ``sphere``: no table; the target has a uniformly random rotation, so it is seen from the
  whole view sphere; clutter floats around it.
Occluders are boxes and cylinders that are not in the models folder (never annotated); they
are placed between the camera and the target so that they often hide part of it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from model.data.depth_render import Plane, PosedMesh
from model.data.objects import ObjectModel

VIEWS = ("hemisphere", "sphere")
# What the hemisphere scene stands in: a table disc alone, a table with the four walls of a bin
# around the target, a table before a wall, or nothing (the objects float, as on a cluttered shelf
# seen from afar).
BACKDROPS = ("table", "bin", "wall", "none")
_WALL_THICKNESS_M = 0.015
# Ranges of occluder sizes (m): boxes get width/depth, cylinders a radius, both a height.
_BOX_SIDE_M = (0.03, 0.08)
_CYLINDER_RADIUS_M = (0.015, 0.04)
_OCCLUDER_HEIGHT_M = (0.06, 0.20)
_GAP_M = 0.005  # minimum free space between footprints
_PLACEMENT_TRIES = 20


@dataclass(frozen=True)
class SceneConfig:
    """What ``sample_scene`` draws from. Ranges are (min, max); angles in degrees."""

    views: str = "hemisphere"
    distance_m: tuple[float, float] = (0.6, 1.1)  # Linemod's test depths are 0.60-1.10 m
    elevation_deg: tuple[float, float] = (10.0, 80.0)
    roll_deg: float = 15.0
    centre_jitter_m: float = 0.03
    clutter: int = 3
    occluders: int = 1
    table_radius_m: float = 0.6
    backdrop: str = "table"

    def __post_init__(self) -> None:
        if self.views not in VIEWS:
            raise ValueError(f"views must be one of {VIEWS}, got {self.views!r}")
        if self.backdrop not in BACKDROPS:
            raise ValueError(f"backdrop must be one of {BACKDROPS}, got {self.backdrop!r}")
        lo, hi = self.distance_m
        if not 0 < lo <= hi:
            raise ValueError(f"distance_m must satisfy 0 < min <= max, got {self.distance_m}")
        lo, hi = self.elevation_deg
        if not -90.0 <= lo <= hi <= 90.0:
            raise ValueError(f"elevation_deg must satisfy -90 <= min <= max <= 90, got {self.elevation_deg}")
        for name in ("roll_deg", "centre_jitter_m", "clutter", "occluders", "table_radius_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Placement:
    """One mesh in the camera frame: x_cam = R x + t. obj_id None marks an occluder.

    vertices: (V, 3) m in the model frame; faces: (F, 3); R: (3, 3); t: (3,) m.
    """

    obj_id: int | None
    vertices: np.ndarray
    faces: np.ndarray
    R: np.ndarray
    t: np.ndarray

    def posed(self) -> PosedMesh:
        return PosedMesh.from_pose(self.vertices, self.faces, self.R, self.t)


@dataclass(frozen=True)
class Scene:
    """placements[0] is the target. R_w2c, t_w2c (m): table frame -> camera, None for sphere."""

    placements: list[Placement]
    plane: Plane | None
    R_w2c: np.ndarray | None
    t_w2c: np.ndarray | None


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World -> OpenCV camera (R, t) for a camera at eye looking at target.

    The image's "up" (-y) follows ``up`` (default world +Z, or +X when looking along Z).
    """
    forward = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    if up is None:
        up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ np.asarray(eye, dtype=np.float64)


def sample_scene(
    target: ObjectModel,
    others: Sequence[ObjectModel],
    config: SceneConfig,
    rng: np.random.Generator,
    near: float = 0.1,
) -> Scene:
    """A random scene around target; clutter is drawn from others without repeats.

    Clutter and occluders that would come closer to the camera than ``near`` are left out.
    """
    if config.views == "hemisphere":
        return _table_scene(target, others, config, rng, near)
    return _floating_scene(target, others, config, rng, near)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _occluder_mesh(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, float]:
    """A box or cylinder centred at its origin: (vertices, faces, footprint radius, height)."""
    height = _uniform(rng, _OCCLUDER_HEIGHT_M)
    if rng.random() < 0.5:
        w, d = _uniform(rng, _BOX_SIDE_M), _uniform(rng, _BOX_SIDE_M)
        mesh = trimesh.creation.box((w, d, height))
        footprint = math.hypot(w, d) / 2.0
    else:
        radius = _uniform(rng, _CYLINDER_RADIUS_M)
        mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=32)
        footprint = radius
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), footprint, height


def _clear_of_camera(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, near: float) -> bool:
    return float((vertices @ R[2] + t[2]).min()) >= near


def _table_scene(target: ObjectModel, others: Sequence[ObjectModel], config: SceneConfig,
                 rng: np.random.Generator, near: float) -> Scene:
    # Camera first: occluders are placed towards it.
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    lo, hi = (math.sin(math.radians(e)) for e in config.elevation_deg)
    elevation = math.asin(rng.uniform(lo, hi))  # uniform over the spherical zone's area
    distance = _uniform(rng, config.distance_m)
    height = float(target.bbox_size[2])
    centre = np.array([0.0, 0.0, height / 2.0])
    toward_camera = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                              math.sin(elevation)])
    eye = centre + distance * toward_camera
    jitter = rng.uniform(-1.0, 1.0, 3) * config.centre_jitter_m
    R_look, t_look = look_at(eye, centre + jitter)
    roll = Rotation.from_rotvec([0.0, 0.0, math.radians(rng.uniform(-config.roll_deg, config.roll_deg))]).as_matrix()
    R_w2c = roll @ R_look
    t_w2c = roll @ t_look

    def to_camera(obj_id: int | None, vertices: np.ndarray, faces: np.ndarray, R_world: np.ndarray,
                  t_world: np.ndarray) -> Placement:
        return Placement(obj_id, vertices, faces, R_w2c @ R_world, R_w2c @ t_world + t_w2c)

    def standing(obj: ObjectModel, xy: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        # The origin is the bounding-box centre, so lift the object until its bottom is at z = 0.
        return _yaw(yaw), np.array([xy[0], xy[1], -obj.bbox_min[2]])

    R, t = standing(target, np.zeros(2), rng.uniform(0.0, 2.0 * math.pi))
    placements = [to_camera(target.obj_id, target.vertices, target.faces, R, t)]
    footprints = [(np.zeros(2), _footprint(target))]

    def free(xy: np.ndarray, radius: float) -> bool:
        return all(np.linalg.norm(xy - c) >= r + radius + _GAP_M for c, r in footprints)

    clutter = _choose(others, config.clutter, rng)
    for obj in clutter:
        radius = _footprint(obj)
        for _ in range(_PLACEMENT_TRIES):
            rho = footprints[0][1] + radius + rng.uniform(_GAP_M, 0.15)
            angle = rng.uniform(0.0, 2.0 * math.pi)
            xy = rho * np.array([math.cos(angle), math.sin(angle)])
            if free(xy, radius):
                R, t = standing(obj, xy, rng.uniform(0.0, 2.0 * math.pi))
                placement = to_camera(obj.obj_id, obj.vertices, obj.faces, R, t)
                if _clear_of_camera(obj.vertices, placement.R, placement.t, near):
                    placements.append(placement)
                    footprints.append((xy, radius))
                break

    ahead = toward_camera[:2] / max(np.linalg.norm(toward_camera[:2]), 1e-9)
    side = np.array([-ahead[1], ahead[0]])
    reach = distance * math.cos(elevation)
    for _ in range(config.occluders):
        vertices, faces, radius, occ_height = _occluder_mesh(rng)
        for _ in range(_PLACEMENT_TRIES):
            s_min = footprints[0][1] + radius + _GAP_M
            along = rng.uniform(s_min, max(s_min, min(0.35, 0.6 * reach)))
            across = rng.uniform(-1.0, 1.0) * (footprints[0][1] + radius)
            xy = along * ahead + across * side
            if free(xy, radius):
                placement = to_camera(None, vertices, faces, _yaw(rng.uniform(0.0, 2.0 * math.pi)),
                                      np.array([xy[0], xy[1], occ_height / 2.0]))
                if _clear_of_camera(vertices, placement.R, placement.t, near):
                    placements.append(placement)
                    footprints.append((xy, radius))
                break

    for vertices, faces, R_world, t_world in _backdrop_walls(config.backdrop, ahead, footprints[0][1], rng):
        placement = to_camera(None, vertices, faces, R_world, t_world)
        if _clear_of_camera(vertices, placement.R, placement.t, near):
            placements.append(placement)
    plane = None if config.backdrop == "none" else Plane(normal=R_w2c[:, 2].copy(), centre=t_w2c.copy(),
                                                         radius=config.table_radius_m)
    return Scene(placements=placements, plane=plane, R_w2c=R_w2c, t_w2c=t_w2c)


def _backdrop_walls(backdrop: str, ahead: np.ndarray, footprint: float, rng: np.random.Generator
                    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Wall meshes on the table frame: (vertices, faces, R, t) each, never annotated.

    ahead: (2,) unit, from the target towards the camera; footprint: the target's radius (m)."""
    walls = []
    if backdrop == "wall":
        width, height = rng.uniform(0.8, 1.6), rng.uniform(0.5, 1.0)
        box = trimesh.creation.box((_WALL_THICKNESS_M, width, height))
        back = footprint + rng.uniform(0.03, 0.4)
        yaw = math.atan2(ahead[1], ahead[0]) + rng.uniform(-0.4, 0.4)
        direction = np.array([math.cos(yaw), math.sin(yaw)])
        walls.append((box, _yaw(yaw), np.array([*(-back * direction), height / 2.0])))
    elif backdrop == "bin":
        half = footprint + rng.uniform(0.03, 0.2)
        height = rng.uniform(0.06, 0.25)
        yaw = rng.uniform(0.0, 2.0 * math.pi)
        for k in range(4):
            angle = yaw + k * math.pi / 2.0
            box = trimesh.creation.box((_WALL_THICKNESS_M, 2.0 * half, height))
            centre = half * np.array([math.cos(angle), math.sin(angle)])
            walls.append((box, _yaw(angle), np.array([*centre, height / 2.0])))
    return [(np.asarray(b.vertices, dtype=np.float64), np.asarray(b.faces, dtype=np.int64), R, t)
            for b, R, t in walls]


def _floating_scene(target: ObjectModel, others: Sequence[ObjectModel], config: SceneConfig,
                    rng: np.random.Generator, near: float) -> Scene:
    distance = _uniform(rng, config.distance_m)
    offset = rng.uniform(-1.0, 1.0, 2) * config.centre_jitter_m
    t_target = np.array([offset[0], offset[1], distance])
    placements = [Placement(target.obj_id, target.vertices, target.faces,
                            Rotation.random(random_state=rng).as_matrix(), t_target)]
    spheres = [(t_target, _bounding_radius(target))]

    def free(centre: np.ndarray, radius: float) -> bool:
        return all(np.linalg.norm(centre - c) >= r + radius + _GAP_M for c, r in spheres)

    for obj in _choose(others, config.clutter, rng):
        radius = _bounding_radius(obj)
        for _ in range(_PLACEMENT_TRIES):
            rho = spheres[0][1] + radius + rng.uniform(_GAP_M, 0.15)
            angle = rng.uniform(0.0, 2.0 * math.pi)
            centre = t_target + np.array([rho * math.cos(angle), rho * math.sin(angle), rng.uniform(-0.1, 0.1)])
            if free(centre, radius):
                R = Rotation.random(random_state=rng).as_matrix()
                if _clear_of_camera(obj.vertices, R, centre, near):
                    placements.append(Placement(obj.obj_id, obj.vertices, obj.faces, R, centre))
                    spheres.append((centre, radius))
                break

    for _ in range(config.occluders):
        vertices, faces, footprint, occ_height = _occluder_mesh(rng)
        radius = math.hypot(footprint, occ_height / 2.0)
        for _ in range(_PLACEMENT_TRIES):
            # On the line of sight to the target, shifted sideways by up to both radii.
            depth = t_target[2] * rng.uniform(0.5, 0.8)
            reach = spheres[0][1] * depth / t_target[2] + radius
            angle = rng.uniform(0.0, 2.0 * math.pi)
            lateral = rng.uniform(0.0, 1.0) * reach * np.array([math.cos(angle), math.sin(angle)])
            centre = np.array([*(t_target[:2] * depth / t_target[2] + lateral), depth])
            if free(centre, radius):
                R = Rotation.random(random_state=rng).as_matrix()
                if _clear_of_camera(vertices, R, centre, near):
                    placements.append(Placement(None, vertices, faces, R, centre))
                    spheres.append((centre, radius))
                break
    return Scene(placements=placements, plane=None, R_w2c=None, t_w2c=None)


def _choose(objects: Sequence[ObjectModel], count: int, rng: np.random.Generator) -> list[ObjectModel]:
    count = min(count, len(objects))
    return [objects[i] for i in rng.choice(len(objects), size=count, replace=False)] if count else []


def _footprint(obj: ObjectModel) -> float:
    """Radius (m) of the object's shadow on the table around its origin (it only turns about Z)."""
    return float(np.linalg.norm(obj.vertices[:, :2], axis=1).max())


def _bounding_radius(obj: ObjectModel) -> float:
    return float(np.linalg.norm(obj.vertices, axis=1).max())
