"""Training scenes: an object's observed cloud with its ground-truth pose, from a BOP dataset
on disk or rendered on the fly.

A source yields :class:`TrainScene` values; the trainer turns them into network-frame tensors.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from model.data.depth_render import PosedMesh, render
from model.data.objects import ObjectModel
from model.data.pointcloud import CameraIntrinsics, backproject


@dataclass(frozen=True)
class TrainScene:
    obj_id: int
    points: np.ndarray  # (P, 3) observed surface, camera frame, metres
    R: np.ndarray  # (3, 3) ground truth, object -> camera
    t: np.ndarray  # (3,) metres


class SceneSource(Protocol):
    objects: dict[int, ObjectModel]

    def sample(self, rng: np.random.Generator) -> TrainScene: ...


class BopScenes:
    """Every target of a BOP split with at least ``min_points`` valid masked depth pixels.

    Clouds are back-projected once at start-up and kept (subsampled to ``keep_points``), so a
    training step reads memory only.
    """

    def __init__(self, root: str | Path, split: str = "train", keep_points: int = 2048, min_points: int = 64,
                 progress: bool = True):
        from model.data.bop import iter_targets
        from model.data.objects import load_models

        root = Path(root)
        self.objects = load_models(root / "models")
        self.scenes: list[TrainScene] = []
        rng = np.random.default_rng(0)
        targets = iter_targets(root / split)
        if progress:
            from tqdm import tqdm

            targets = tqdm(targets, desc=f"loading {root.name}/{split}", unit="target")
        for target in targets:
            points = backproject(target.depth, target.mask, target.intrinsics)
            if len(points) < min_points:
                continue
            if len(points) > keep_points:
                points = points[rng.choice(len(points), keep_points, replace=False)]
            self.scenes.append(TrainScene(target.obj_id, points.astype(np.float32), target.R, target.t))
        if not self.scenes:
            raise ValueError(f"training data: no target in {root}/{split} has ≥ {min_points} visible depth pixels")

    def __len__(self) -> int:
        return len(self.scenes)

    def sample(self, rng: np.random.Generator) -> TrainScene:
        return self.scenes[int(rng.integers(len(self.scenes)))]


class OnlineScenes:
    """Scenes rendered on the fly: one object at a uniformly random rotation, at a random
    distance and image position, optionally behind a random box occluder, with depth noise.

    Each call renders a full depth image with the CPU z-buffer (~15–30 ms) and back-projects
    the object's visible pixels, so training never sees the same view twice.
    """

    def __init__(self, objects: dict[int, ObjectModel], intrinsics: CameraIntrinsics | None = None, distance: tuple[float, float] = (0.5, 1.0),
                 occluder_prob: float = 0.3, depth_noise_m: float = 0.001, min_points: int = 64):
        self.objects = objects
        self.ids = sorted(objects)
        self.intrinsics = intrinsics or CameraIntrinsics.linemod()
        self.distance = distance
        self.occluder_prob = occluder_prob
        self.depth_noise_m = depth_noise_m
        self.min_points = min_points

    def sample(self, rng: np.random.Generator) -> TrainScene:
        K = self.intrinsics
        while True:
            obj = self.objects[self.ids[int(rng.integers(len(self.ids)))]]
            R = Rotation.random(random_state=rng).as_matrix()
            z = rng.uniform(*self.distance)
            # Keep the object centre at least a radius inside the image.
            margin = 0.5 * obj.diameter * K.fx / z
            u = rng.uniform(margin, K.width - margin)
            v = rng.uniform(margin, K.height - margin)
            t = np.array([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z])
            meshes = [PosedMesh.from_pose(obj.vertices, obj.faces, R, t)]
            if rng.random() < self.occluder_prob:
                meshes.append(_random_occluder(rng, t, obj.diameter))
            rendering = render(meshes, K)
            mask = rendering.visible_mask(0)
            depth = rendering.depth
            if self.depth_noise_m > 0:
                depth = depth + rng.normal(0.0, self.depth_noise_m, depth.shape).astype(np.float32) * (depth > 0)
            points = backproject(depth, mask, K)
            if len(points) >= self.min_points:
                return TrainScene(obj.obj_id, points.astype(np.float32), R, t)


def _random_occluder(rng: np.random.Generator, t: np.ndarray, diameter: float):
    """A box between the camera and the object, offset sideways so it covers part of it."""
    extents = rng.uniform(0.3, 1.0, 3) * diameter
    box = trimesh.creation.box(extents)
    offset = rng.normal(0.0, 0.6 * diameter, 2)
    centre = t * rng.uniform(0.7, 0.9)
    centre[:2] += offset
    return PosedMesh.from_pose(box.vertices, box.faces, Rotation.random(random_state=rng).as_matrix(), centre)
