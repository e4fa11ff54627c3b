"""Training scenes: an object's observed cloud with its ground-truth pose, from a BOP dataset
on disk or rendered on the fly.

A source yields :class:`TrainScene` values; the trainer turns them into network-frame tensors.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from model.inference.clean import CleanConfig, observed_cloud
from model.data.generate import draw_visible_scene
from model.data.masks import corrupt_mask
from model.data.objects import ObjectModel
from model.data.pointcloud import CameraIntrinsics, backproject
from model.data.scene import SceneConfig
from model.data.sensor import SensorNoise, apply_sensor_noise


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
    """Every target of a BOP split with at least ``min_points`` valid masked depth pixels, from one
    dataset root or several (which must share their models).

    Clouds are back-projected once at start-up and kept (subsampled to ``keep_points``), so a
    training step reads memory only. ``corrupt_masks`` first gives each target's mask a random
    segmenter-like error (:func:`model.data.masks.corrupt_mask`, its neighbours the image's other
    annotated objects); ``clean`` then cleans it as inference does (:mod:`model.inference.clean`), so the
    network trains on the clouds it will see.
    """

    def __init__(self, root: str | Path | list[str | Path], split: str = "train", keep_points: int = 2048,
                 min_points: int = 64, progress: bool = True, corrupt_masks: bool = False,
                 clean: CleanConfig | None = None, seed: int = 0):
        from itertools import groupby

        from model.data.bop import iter_targets
        from model.data.objects import load_models

        roots = [Path(r) for r in (root if isinstance(root, list) else [root])]
        self.objects = load_models(roots[0] / "models")
        self.scenes: list[TrainScene] = []
        rng = np.random.default_rng(seed)
        targets = (t for r in roots for t in iter_targets(r / split))
        if progress:
            from tqdm import tqdm

            targets = tqdm(targets, desc=f"loading {split}", unit="target")
        for _, image in groupby(targets, key=lambda g: (g.scene_id, g.im_id)):
            image = list(image)
            for target in image:
                points = self._cloud(target, image, corrupt_masks, clean, rng)
                if len(points) < min_points:
                    continue
                if len(points) > keep_points:
                    points = points[rng.choice(len(points), keep_points, replace=False)]
                self.scenes.append(TrainScene(target.obj_id, points.astype(np.float32), target.R, target.t))
        if not self.scenes:
            raise ValueError(f"training data: no target in {roots} ({split}) has ≥ {min_points} visible depth pixels")

    def _cloud(self, target, image: list, corrupt: bool, clean: CleanConfig | None,
               rng: np.random.Generator) -> np.ndarray:
        mask = target.mask
        if corrupt:
            others = [g.mask for g in image if g is not target]
            neighbours = np.logical_or.reduce(others) if others else None
            mask = corrupt_mask(mask, rng, neighbours)
        return observed_cloud(target.depth, mask, target.intrinsics, self.objects[target.obj_id].diameter, clean)

    def __len__(self) -> int:
        return len(self.scenes)

    def sample(self, rng: np.random.Generator) -> TrainScene:
        return self.scenes[int(rng.integers(len(self.scenes)))]


class OnlineScenes:
    """Scenes rendered on the fly with the dataset generator's scene sampler and sensor model,
    so training never sees the same view twice. A full render per scene (~20–300 ms with
    clutter), so this suits fast machines; on two cores a pre-rendered split is quicker."""

    def __init__(self, objects: dict[int, ObjectModel], scene: SceneConfig = SceneConfig(),
                 noise: SensorNoise | None = SensorNoise(), intrinsics: CameraIntrinsics | None = None,
                 min_target_visib: float = 0.3, min_points: int = 64):
        self.objects = objects
        self.ids = sorted(objects)
        self.scene = scene
        self.noise = noise
        self.intrinsics = intrinsics or CameraIntrinsics.linemod()
        self.min_target_visib = min_target_visib
        self.min_points = min_points

    def sample(self, rng: np.random.Generator) -> TrainScene:
        K = self.intrinsics
        while True:
            target = self.objects[self.ids[int(rng.integers(len(self.ids)))]]
            others = [o for k, o in self.objects.items() if k != target.obj_id]
            scene, view = draw_visible_scene(target, others, self.scene, K, self.min_target_visib, rng)
            depth = view.depth if self.noise is None else apply_sensor_noise(view.depth, view.normal, K, self.noise, rng)
            points = backproject(depth, view.visible_mask(0), K)
            if len(points) >= self.min_points:
                placement = scene.placements[0]
                return TrainScene(target.obj_id, points.astype(np.float32), placement.R, placement.t)
