"""The ground truth of a BOP split as scoring reads it: the targets file, the models (with their
symmetries), each image's poses, camera and test depth, and the visibility fractions, read from
``scene_gt_info.json`` or measured as bop_toolkit's ``calc_gt_info`` does."""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from model.data.objects import MODELS_INFO, model_filename, read_models_info
from model.evaluation.bop19.errors import VSD_DELTA, ray_lengths, visible
from model.evaluation.bop19.symmetry import symmetries
from model.evaluation.raster import render_depths, window_of

MIN_TARGET_VISIB = 0.1  # bop_toolkit's enumerate_test_targets, for splits without a targets file
TARGETS_FILE = "test_targets_bop19.json"
# mm: renderings leave out triangles closer to the camera than this (see model.evaluation.raster).
NEAR = 10.0


@dataclass(frozen=True)
class Target:
    """One entry of test_targets_bop19.json: find ``inst_count`` instances of ``obj_id``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass
class Model:
    """What scoring needs of one object: ``vertices (V, 3)`` mm, ``faces (F, 3)``, diameter mm,
    ``syms (S, 4, 4)``, and whether the mesh is closed and wound outwards (back faces culled)."""

    vertices: np.ndarray
    faces: np.ndarray
    diameter: float
    syms: np.ndarray
    closed: bool


def read_targets(path: Path | str) -> list[Target]:
    """The entries of a test_targets_bop19.json."""
    path = Path(path)
    raw = json.loads(path.read_text())
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a list of targets")
    try:
        return [Target(int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]), int(t["inst_count"])) for t in raw]
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: a target lacks {e}; each needs scene_id, im_id, obj_id, inst_count") from None


def load_model(folder: Path, obj_id: int, info: dict) -> Model:
    """One object of a BOP models folder (``obj_XXXXXX.ply`` in mm) with its checked symmetries."""
    import trimesh

    path = folder / model_filename(obj_id)
    if not path.is_file():
        raise ValueError(f"mesh {path} of object {obj_id} is missing")
    mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    closed = bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)
    return Model(vertices, faces, float(info["diameter"]), symmetries(info, obj_id), closed)


def models_folder(root: Path) -> Path:
    """``models_eval/`` where the dataset has it (what BOP scores with), else ``models/``."""
    return root / "models_eval" if (root / "models_eval" / "models_info.json").is_file() else root / "models"


def read_depth_mm(path: Path, depth_scale: float) -> np.ndarray:
    """(H, W) float64 z-depth in mm of a BOP depth PNG; 0 = no measurement."""
    if not path.is_file():
        raise ValueError(f"depth image {path} is missing")
    with PILImage.open(path) as image:
        return np.asarray(image).astype(np.float64) * depth_scale


class Split:
    """The ground truth of a BOP split as scoring reads it, image by image and only once: poses,
    cameras, test depth, visibility fractions and the object models."""

    def __init__(self, root: Path | str, split: str) -> None:
        self.root = Path(root)
        self.dir = self.root / split
        folder = models_folder(self.root)
        self._models_dir = folder
        info_path = folder / MODELS_INFO
        if not info_path.is_file():
            raise ValueError(f"{info_path} is missing")
        self._info = read_models_info(info_path)
        self._models: dict[int, Model] = {}
        self._scenes: dict[int, tuple[dict, dict, dict | None]] = {}

    def scene_ids(self) -> list[int]:
        if not self.dir.is_dir():
            raise ValueError(f"split folder {self.dir} does not exist")
        return sorted(int(p.name) for p in self.dir.iterdir() if p.is_dir() and p.name.isdigit())

    def model(self, obj_id: int) -> Model:
        if obj_id not in self._models:
            if obj_id not in self._info:
                raise ValueError(f"object {obj_id} is not in {self._models_dir / MODELS_INFO}")
            self._models[obj_id] = load_model(self._models_dir, obj_id, self._info[obj_id])
        return self._models[obj_id]

    def _scene(self, scene_id: int) -> tuple[dict, dict, dict | None]:
        if scene_id not in self._scenes:
            scene = self.dir / f"{scene_id:06d}"
            info = scene / "scene_gt_info.json"
            self._scenes = {scene_id: (_read_json(scene / "scene_gt.json"), _read_json(scene / "scene_camera.json"),
                                       _read_json(info) if info.is_file() else None)}  # one scene at a time
        return self._scenes[scene_id]

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self._scene(scene_id)[0])

    def image(self, scene_id: int, im_id: int) -> SplitImage:
        gts, cameras, infos = self._scene(scene_id)
        where = self.dir / f"{scene_id:06d}"
        if im_id not in gts or im_id not in cameras:
            raise ValueError(f"{where}: image {im_id} is not in both scene_gt.json and scene_camera.json")
        cam = cameras[im_id]
        visib = None
        if infos is not None:
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                raise ValueError(f"{where / 'scene_gt_info.json'}: image {im_id} does not list every instance")
            visib = np.array([float(g["visib_fract"]) for g in infos[im_id]])
        return SplitImage(self, where / "depth" / f"{im_id:06d}.png", float(cam.get("depth_scale", 1.0)),
                          np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3),
                          [int(g["obj_id"]) for g in gts[im_id]], [_R(g) for g in gts[im_id]],
                          [_t(g) for g in gts[im_id]], visib)


@dataclass
class SplitImage:
    """One test image: ``K (3, 3)``; per instance obj_ids, ``R (3, 3)``, ``t (3,)`` mm; the test
    depth and the visibility fractions are read or measured on first use."""

    split: Split
    depth_path: Path
    depth_scale: float
    K: np.ndarray
    obj_ids: list[int]
    R: list[np.ndarray]
    t: list[np.ndarray]
    _visib: np.ndarray | None = None
    _depth: np.ndarray | None = None

    @property
    def depth(self) -> np.ndarray:
        """(H, W) test z-depth in mm."""
        if self._depth is None:
            self._depth = read_depth_mm(self.depth_path, self.depth_scale)
        return self._depth

    @property
    def visib(self) -> np.ndarray:
        """(G,) visib_fract per instance: scene_gt_info.json's, else measured as calc_gt_info does."""
        if self._visib is None:
            poses = [(self.split.model(o), R, t) for o, R, t in zip(self.obj_ids, self.R, self.t)]
            self._visib = visib_fractions(self.depth, self.K, poses)
        return self._visib


def split_targets(split: Split) -> tuple[list[Target], str]:
    """The split's targets and where they came from: ``test_targets_bop19.json``, or where the
    dataset has none, bop_toolkit's rule for writing it (per image and object, the instances
    with visib_fract >= 0.1)."""
    path = split.root / TARGETS_FILE
    if path.is_file():
        return read_targets(path), TARGETS_FILE
    targets = []
    for scene_id in split.scene_ids():
        for im_id in split.image_ids(scene_id):
            image = split.image(scene_id, im_id)
            counts: dict[int, int] = {}
            for o, v in zip(image.obj_ids, image.visib):
                if v >= MIN_TARGET_VISIB:
                    counts[o] = counts.get(o, 0) + 1
            targets += [Target(scene_id, im_id, o, n) for o, n in sorted(counts.items())]
    return targets, f"instances with visib_fract >= {MIN_TARGET_VISIB} ({TARGETS_FILE} missing)"


def visib_fractions(depth_test: np.ndarray, K: np.ndarray, poses: Sequence[tuple[Model, np.ndarray, np.ndarray]],
                    delta: float = VSD_DELTA) -> np.ndarray:
    """``visib_fract`` of each ground-truth instance, as bop_toolkit's calc_gt_info measures it:
    the instance rendered alone, its silhouette counted on a canvas three times the image (so
    that parts outside the image count), visible where the bop19 rule holds against the test
    depth ``(H, W)`` mm. ``poses``: (model, R (3, 3), t (3,) mm) per instance. ``-> (G,)``,
    0 where nothing renders."""
    height, width = depth_test.shape
    canvas = [-width, -height, 2 * width, 2 * height]
    windows = [window_of(m.vertices @ np.asarray(R).T + np.asarray(t), K, canvas, NEAR) for m, R, t in poses]
    dist_test = depth_test * ray_lengths((0, 0, width, height), K)
    out = np.zeros(len(poses))
    for i, (depth, (x0, y0, x1, y1)) in enumerate(zip(posed_depths(poses, windows, K), windows)):
        count_all = int((depth > 0).sum())
        # The part of the window inside the image, in image and in window coordinates.
        u0, v0, u1, v1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        if count_all == 0 or u1 <= u0 or v1 <= v0:
            continue
        inside = depth[v0 - y0:v1 - y0, u0 - x0:u1 - x0] * ray_lengths((u0, v0, u1, v1), K)
        out[i] = visible(dist_test[v0:v1, u0:u1], inside, delta).sum() / count_all
    return out


def posed_depths(poses: Sequence[tuple[Model, np.ndarray, np.ndarray]], windows: Sequence[np.ndarray],
                 K: np.ndarray) -> list[np.ndarray]:
    """Depth renderings (mm) of each (model, R, t) alone in its window, in one rasteriser pass."""
    vertices, faces, layer, closed = [], [], [], []
    base = 0
    for i, (m, R, t) in enumerate(poses):
        vertices.append(m.vertices @ np.asarray(R).T + np.asarray(t))
        faces.append(m.faces + base)
        layer.append(np.full(len(m.faces), i))
        closed.append(np.full(len(m.faces), m.closed))
        base += len(m.vertices)
    if not poses:
        return []
    return render_depths(np.concatenate(vertices), np.concatenate(faces), np.concatenate(layer),
                         np.stack(windows), K, near=NEAR, closed=np.concatenate(closed))


def _R(gt: dict) -> np.ndarray:
    return np.asarray(gt["cam_R_m2c"], dtype=np.float64).reshape(3, 3)


def _t(gt: dict) -> np.ndarray:
    return np.asarray(gt["cam_t_m2c"], dtype=np.float64).reshape(3)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise ValueError(f"{path} is missing")
    return {int(k): v for k, v in json.loads(path.read_text()).items()}
