"""Just enough of the BOP format for the client: read a scene's frames, write a results CSV.

A scene folder holds ``scene_camera.json`` (``cam_K``, ``depth_scale`` per image),
``scene_gt.json`` (the objects of each image), ``depth/{im_id:06d}.png`` (uint16, × depth_scale
= mm), ``mask_visib/{im_id:06d}_{gt_id:06d}.png`` and ``scene_gt_info.json`` (each object's
``bbox_visib`` and ``bbox_obj``, ``[x, y, width, height]`` px). The results CSV is BOP19's
``scene_id,im_id,obj_id,score,R,t,time`` with R row-major, t in millimetres and time in seconds
per image.
"""
from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from client.types import Box, Frame, FrameResult, InferenceParams, Intrinsics, ObjectQuery

CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
# Which box of scene_gt_info.json a query sends in place of the mask: the visible part's or the
# whole object's (which may reach outside the image).
SceneBoxes = Literal["visib", "obj"]
BOX_FIELDS: dict[str, str] = {"visib": "bbox_visib", "obj": "bbox_obj"}


@dataclass(frozen=True)
class SceneFrame:
    scene_id: int
    im_id: int
    frame: Frame


def read_png(path: Path) -> np.ndarray:
    """A PNG as an array: uint16 for 16-bit images, uint8 otherwise."""
    with Image.open(path) as image:
        array = np.asarray(image)
    if array.dtype == np.int32:  # Pillow's mode "I" for 16-bit greyscale
        array = array.astype(np.uint16)
    return array


def read_scene(scene_dir: str | Path, params: InferenceParams = InferenceParams(),
               max_frames: int | None = None, boxes: SceneBoxes | None = None) -> Iterator[SceneFrame]:
    """The scene's images in id order, each with a query per ground-truth instance: its visible
    mask, or with ``boxes`` its box from scene_gt_info.json (an instance out of sight, whose box
    BOP writes as [-1, -1, -1, -1], is left out); instances of the same object are numbered
    0, 1, ... in ground-truth order."""
    scene_dir = Path(scene_dir)
    if boxes is not None and boxes not in BOX_FIELDS:
        raise ValueError(f"boxes: expected one of {sorted(BOX_FIELDS)}, got {boxes!r}")
    needed = ["scene_camera.json", "scene_gt.json"] + (["scene_gt_info.json"] if boxes is not None else [])
    for name in needed:
        if not (scene_dir / name).is_file():
            raise ValueError(f"{scene_dir} is not a BOP scene folder: {name} is missing")
    scene_id = int(scene_dir.name) if scene_dir.name.isdigit() else 0
    cameras = json.loads((scene_dir / "scene_camera.json").read_text())
    gts = json.loads((scene_dir / "scene_gt.json").read_text())
    infos = json.loads((scene_dir / "scene_gt_info.json").read_text()) if boxes is not None else {}
    for count, im_key in enumerate(sorted(cameras, key=int)):
        if max_frames is not None and count >= max_frames:
            return
        im_id = int(im_key)
        camera = cameras[im_key]
        depth = read_png(scene_dir / "depth" / f"{im_id:06d}.png")
        height, width = depth.shape
        K = np.asarray(camera["cam_K"], dtype=np.float64).reshape(3, 3)
        intrinsics = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        queries = []
        seen: dict[int, int] = {}
        for gt_id, gt in enumerate(gts.get(im_key, [])):
            obj_id = int(gt["obj_id"])
            instance = seen.get(obj_id, 0)
            seen[obj_id] = instance + 1
            if boxes is None:
                mask = read_png(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png")
                queries.append(ObjectQuery(object_id=obj_id, mask=mask, instance=instance))
                continue
            x, y, w, h = (int(v) for v in infos[im_key][gt_id][BOX_FIELDS[boxes]])
            if w > 0 and h > 0:
                queries.append(ObjectQuery(object_id=obj_id, box=Box(x, y, w, h), instance=instance))
        frame = Frame(depth=depth, depth_unit="mm", depth_scale=float(camera.get("depth_scale", 1.0)),
                      intrinsics=intrinsics, objects=queries, params=params, request_id=f"{scene_id}/{im_id}")
        yield SceneFrame(scene_id, im_id, frame)


def csv_rows(scene: SceneFrame, result: FrameResult, seconds: float) -> list[tuple]:
    """BOP result rows of one image: the selected pose of every object that was estimated,
    ``seconds`` the image's processing time.
    BOP ranks by a larger-is-better score, so the score is 1 / (1 + rank_key) of the key the
    hypotheses were ranked by (Hypothesis.rank_key)."""
    rows = []
    for obj in result.objects:
        best = obj.best
        if best is None:
            continue
        rows.append((
            scene.scene_id, scene.im_id, obj.object_id, f"{1.0 / (1.0 + best.rank_key):.6g}",
            " ".join(f"{v:.8f}" for v in best.R.reshape(9)),
            " ".join(f"{v * 1000.0:.4f}" for v in best.t),
            f"{seconds:.4f}",
        ))
    return rows


def write_csv(path: str | Path, rows: Iterable[tuple]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_HEADER)
        writer.writerows(rows)
