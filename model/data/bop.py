"""BOP scene files: read and write them, and iterate over annotated targets.

Layout (BOP's): DATASET/{split}/{scene_id:06d}/ with scene_camera.json, scene_gt.json,
scene_gt_info.json, depth/{im_id:06d}.png, mask/{im_id:06d}_{gt:06d}.png and
mask_visib/{im_id:06d}_{gt:06d}.png; DATASET/camera.json and DATASET/models/.
Files are in millimetres (depth PNG value x depth_scale = mm); everything returned here is in
metres. JSON files are dicts keyed by the unpadded image id, one key per line as BOP writes them.
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from model.data.pointcloud import CameraIntrinsics

MM = 1000.0  # millimetres per metre
# BOP's inout.save_im uses compression 3: fast, and within a few % of the default's size.
_PNG_COMPRESS_LEVEL = 3


@dataclass(frozen=True)
class SceneCamera:
    """One entry of scene_camera.json. K: (3, 3); R_w2c: (3, 3) or None; t_w2c: (3,) m or None."""

    K: np.ndarray
    depth_scale: float
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None

    def intrinsics(self, width: int, height: int) -> CameraIntrinsics:
        return CameraIntrinsics.from_K(self.K, width, height)


@dataclass(frozen=True)
class GtInstance:
    """One entry of scene_gt.json: x_cam = R x_model + t. R: (3, 3); t: (3,) m."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class GtInfo:
    """One entry of scene_gt_info.json. Boxes are BOP's [x, y, w, h] in px, [-1]*4 if invisible."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


# ----------------------------------------------------------------------------- JSON files


def read_json(path: Path | str) -> dict:
    """A BOP JSON file; top-level keys that are integers become ints."""
    raw = json.loads(Path(path).read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    return {int(k) if k.lstrip("-").isdigit() else k: v for k, v in raw.items()}


def write_json_text(content: dict) -> str:
    """BOP's layout: one top-level key per line in numeric order, inner keys sorted."""
    items = sorted(content.items(), key=lambda kv: int(kv[0]))
    lines = [f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in items]
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _field(entry: dict, name: str, where: str, size: int | None = None) -> np.ndarray | object:
    if name not in entry:
        raise ValueError(f"{where}: missing field '{name}'")
    value = entry[name]
    if size is None:
        return value
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.size != size:
        raise ValueError(f"{where}: '{name}' must have {size} numbers, got {array.size}")
    return array


def read_scene_camera(path: Path | str) -> dict[int, SceneCamera]:
    cameras = {}
    for im_id, entry in read_json(path).items():
        where = f"{path} [{im_id}]"
        K = _field(entry, "cam_K", where, 9).reshape(3, 3)
        scale = float(_field(entry, "depth_scale", where))
        if not scale > 0:
            raise ValueError(f"{where}: 'depth_scale' must be > 0, got {scale}")
        R_w2c = t_w2c = None
        if "cam_R_w2c" in entry:
            R_w2c = _field(entry, "cam_R_w2c", where, 9).reshape(3, 3)
            t_w2c = _field(entry, "cam_t_w2c", where, 3) / MM
        cameras[im_id] = SceneCamera(K=K, depth_scale=scale, R_w2c=R_w2c, t_w2c=t_w2c)
    return cameras


def write_scene_camera(path: Path | str, cameras: dict[int, SceneCamera]) -> None:
    content = {}
    for im_id, cam in cameras.items():
        entry = {"cam_K": _floats(cam.K), "depth_scale": float(cam.depth_scale)}
        if cam.R_w2c is not None and cam.t_w2c is not None:
            entry["cam_R_w2c"] = _floats(cam.R_w2c)
            entry["cam_t_w2c"] = _floats(np.asarray(cam.t_w2c) * MM)
        content[im_id] = entry
    Path(path).write_text(write_json_text(content))


def read_scene_gt(path: Path | str) -> dict[int, list[GtInstance]]:
    gts = {}
    for im_id, entries in read_json(path).items():
        instances = []
        for gt_index, entry in enumerate(entries):
            where = f"{path} [{im_id}][{gt_index}]"
            instances.append(GtInstance(
                obj_id=int(_field(entry, "obj_id", where)),
                R=_field(entry, "cam_R_m2c", where, 9).reshape(3, 3),
                t=_field(entry, "cam_t_m2c", where, 3) / MM,
            ))
        gts[im_id] = instances
    return gts


def write_scene_gt(path: Path | str, gts: dict[int, list[GtInstance]]) -> None:
    content = {
        im_id: [{"obj_id": int(g.obj_id), "cam_R_m2c": _floats(g.R), "cam_t_m2c": _floats(np.asarray(g.t) * MM)}
                for g in instances]
        for im_id, instances in gts.items()
    }
    Path(path).write_text(write_json_text(content))


_GT_INFO_INT_FIELDS = ("px_count_all", "px_count_valid", "px_count_visib")


def read_scene_gt_info(path: Path | str) -> dict[int, list[GtInfo]]:
    infos = {}
    for im_id, entries in read_json(path).items():
        items = []
        for gt_index, entry in enumerate(entries):
            where = f"{path} [{im_id}][{gt_index}]"
            boxes = [tuple(int(x) for x in _field(entry, name, where, 4)) for name in ("bbox_obj", "bbox_visib")]
            counts = [int(_field(entry, name, where)) for name in _GT_INFO_INT_FIELDS]
            items.append(GtInfo(boxes[0], boxes[1], *counts, visib_fract=float(_field(entry, "visib_fract", where))))
        infos[im_id] = items
    return infos


def write_scene_gt_info(path: Path | str, infos: dict[int, list[GtInfo]]) -> None:
    content = {
        im_id: [{"bbox_obj": [int(x) for x in g.bbox_obj], "bbox_visib": [int(x) for x in g.bbox_visib],
                 "px_count_all": int(g.px_count_all), "px_count_valid": int(g.px_count_valid),
                 "px_count_visib": int(g.px_count_visib), "visib_fract": float(g.visib_fract)}
                for g in items]
        for im_id, items in infos.items()
    }
    Path(path).write_text(write_json_text(content))


def read_camera_json(path: Path | str) -> tuple[CameraIntrinsics, float]:
    """DATASET/camera.json -> (intrinsics, depth_scale)."""
    entry = json.loads(Path(path).read_text())
    where = str(path)
    values = {name: _field(entry, name, where) for name in ("fx", "fy", "cx", "cy", "width", "height")}
    intrinsics = CameraIntrinsics(
        fx=float(values["fx"]), fy=float(values["fy"]), cx=float(values["cx"]), cy=float(values["cy"]),
        width=int(values["width"]), height=int(values["height"]),
    )
    return intrinsics, float(entry.get("depth_scale", 1.0))


def write_camera_json(path: Path | str, intrinsics: CameraIntrinsics, depth_scale: float) -> None:
    entry = {"cx": intrinsics.cx, "cy": intrinsics.cy, "depth_scale": float(depth_scale), "fx": intrinsics.fx,
             "fy": intrinsics.fy, "height": intrinsics.height, "width": intrinsics.width}
    Path(path).write_text(json.dumps(entry, sort_keys=True) + "\n")


def _floats(array: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(array, dtype=np.float64).reshape(-1)]


# ----------------------------------------------------------------------------- images


def read_depth(path: Path | str, depth_scale: float) -> np.ndarray:
    """(H, W) float32 Z-depth in metres from a 16-bit PNG (value x depth_scale = mm; 0 = none)."""
    with Image.open(path) as image:
        raw = np.asarray(image)
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
        raise ValueError(f"{path}: depth must be a single-channel integer PNG, got {raw.dtype} {raw.shape}")
    return (raw.astype(np.float64) * (depth_scale / MM)).astype(np.float32)


def write_depth(path: Path | str, depth_m: np.ndarray, depth_scale: float) -> None:
    """Write (H, W) metres as uint16 round(mm / depth_scale); raises if a value does not fit."""
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth_m.shape}")
    if np.any(depth_m < 0) or not np.all(np.isfinite(depth_m)):
        raise ValueError("depth must be finite and >= 0 (0 = no measurement)")
    units = np.round(depth_m.astype(np.float64) * (MM / depth_scale))
    if units.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"depth {depth_m.max():.3f} m does not fit uint16 with depth_scale {depth_scale}")
    Image.fromarray(units.astype(np.uint16)).save(path, compress_level=_PNG_COMPRESS_LEVEL)


def read_mask(path: Path | str) -> np.ndarray:
    """(H, W) bool from an 8-bit mask PNG (255 = object)."""
    with Image.open(path) as image:
        raw = np.asarray(image)
    if raw.ndim != 2:
        raise ValueError(f"{path}: mask must be single-channel, got shape {raw.shape}")
    return raw > 0


def write_mask(path: Path | str, mask: np.ndarray) -> None:
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise ValueError(f"mask must be a (H, W) bool array, got {mask.dtype} {mask.shape}")
    Image.fromarray(mask.astype(np.uint8) * 255).save(path, compress_level=_PNG_COMPRESS_LEVEL)


# ----------------------------------------------------------------------------- layout


def scene_dir(root: Path | str, split: str, scene_id: int) -> Path:
    return Path(root) / split / f"{scene_id:06d}"


def depth_path(scene: Path, im_id: int) -> Path:
    return scene / "depth" / f"{im_id:06d}.png"


def mask_path(scene: Path, im_id: int, gt_index: int, visible: bool = True) -> Path:
    return scene / ("mask_visib" if visible else "mask") / f"{im_id:06d}_{gt_index:06d}.png"


class SceneWriter:
    """Writes one BOP scene folder image by image; ``close`` writes the three JSON files."""

    def __init__(self, scene: Path | str) -> None:
        self.scene = Path(scene)
        for sub in ("depth", "mask", "mask_visib"):
            (self.scene / sub).mkdir(parents=True, exist_ok=True)
        self._cameras: dict[int, SceneCamera] = {}
        self._gts: dict[int, list[GtInstance]] = {}
        self._infos: dict[int, list[GtInfo]] = {}

    def add_image(
        self,
        im_id: int,
        camera: SceneCamera,
        depth_m: np.ndarray,
        gts: list[GtInstance],
        infos: list[GtInfo],
        masks: list[np.ndarray],
        masks_visib: list[np.ndarray],
    ) -> None:
        """Write depth and masks now; masks[i] / masks_visib[i]: (H, W) bool of gts[i]."""
        if im_id in self._cameras:
            raise ValueError(f"image {im_id} was already added to {self.scene}")
        if not len(gts) == len(infos) == len(masks) == len(masks_visib):
            raise ValueError(
                f"gts, infos, masks, masks_visib differ in length: {len(gts)}, {len(infos)}, {len(masks)}, {len(masks_visib)}"
            )
        write_depth(depth_path(self.scene, im_id), depth_m, camera.depth_scale)
        for gt_index, (mask, mask_visib) in enumerate(zip(masks, masks_visib)):
            write_mask(mask_path(self.scene, im_id, gt_index, visible=False), mask)
            write_mask(mask_path(self.scene, im_id, gt_index, visible=True), mask_visib)
        self._cameras[im_id] = camera
        self._gts[im_id] = list(gts)
        self._infos[im_id] = list(infos)

    def close(self) -> None:
        write_scene_camera(self.scene / "scene_camera.json", self._cameras)
        write_scene_gt(self.scene / "scene_gt.json", self._gts)
        write_scene_gt_info(self.scene / "scene_gt_info.json", self._infos)


# ----------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class Target:
    """One annotated object instance in one image.

    R: (3, 3), t: (3,) m (model -> camera); depth: (H, W) float32 m of the whole image;
    mask: (H, W) bool (mask_visib by default); visib_fract, bbox_obj and bbox_visib (BOP's
    ``[x, y, w, h]`` in px, ``[-1] * 4`` for an invisible one) from scene_gt_info, or None when the
    scene has no scene_gt_info.json.
    """

    scene_id: int
    im_id: int
    gt_index: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    intrinsics: CameraIntrinsics
    visib_fract: float | None
    bbox_obj: tuple[int, int, int, int] | None = None
    bbox_visib: tuple[int, int, int, int] | None = None


def scene_ids(split_dir: Path | str) -> list[int]:
    """Scene ids of a split folder (its six-digit sub-folders), sorted."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise ValueError(f"split folder {split_dir} does not exist")
    return sorted(int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())


def iter_targets(
    split_dir: Path | str,
    *,
    obj_ids: Iterable[int] | None = None,
    scenes: Iterable[int] | None = None,
    min_visib_fract: float = 0.0,
    visible_masks: bool = True,
) -> Iterator[Target]:
    """Every GT instance of a split, image by image (each depth image is read once).

    Instances with visib_fract < min_visib_fract are skipped (BOP's test targets use 0.1);
    that needs scene_gt_info.json. visible_masks selects mask_visib (True) or mask (False).
    """
    wanted = None if obj_ids is None else set(obj_ids)
    for scene_id in (scene_ids(split_dir) if scenes is None else sorted(scenes)):
        scene = Path(split_dir) / f"{scene_id:06d}"
        cameras = read_scene_camera(scene / "scene_camera.json")
        gts = read_scene_gt(scene / "scene_gt.json")
        info_path = scene / "scene_gt_info.json"
        infos = read_scene_gt_info(info_path) if info_path.is_file() else None
        if infos is None and min_visib_fract > 0:
            raise ValueError(f"{info_path} is missing, so min_visib_fract={min_visib_fract} cannot be applied")
        for im_id in sorted(gts):
            if im_id not in cameras:
                raise ValueError(f"{scene}: image {im_id} is in scene_gt.json but not in scene_camera.json")
            chosen = [
                (i, g) for i, g in enumerate(gts[im_id])
                if (wanted is None or g.obj_id in wanted)
                and (infos is None or infos[im_id][i].visib_fract >= min_visib_fract)
            ]
            if not chosen:
                continue
            camera = cameras[im_id]
            depth = read_depth(depth_path(scene, im_id), camera.depth_scale)
            intrinsics = camera.intrinsics(width=depth.shape[1], height=depth.shape[0])
            for gt_index, g in chosen:
                path = mask_path(scene, im_id, gt_index, visible=visible_masks)
                if not path.is_file():
                    raise ValueError(f"mask {path} of scene {scene_id} image {im_id} is missing")
                yield Target(
                    scene_id=scene_id, im_id=im_id, gt_index=gt_index, obj_id=g.obj_id, R=g.R, t=g.t,
                    depth=depth, mask=read_mask(path), intrinsics=intrinsics,
                    visib_fract=None if infos is None else infos[im_id][gt_index].visib_fract,
                    bbox_obj=None if infos is None else infos[im_id][gt_index].bbox_obj,
                    bbox_visib=None if infos is None else infos[im_id][gt_index].bbox_visib,
                )
