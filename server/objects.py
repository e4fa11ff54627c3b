"""The objects a server estimates: a BOP models folder, loaded once, with the surface samples
the model sees of each object and its shape's near-symmetries
(:func:`~model.data.shape_symmetry.near_symmetries`, cached beside the latent tables).

Any object that cannot be loaded stops start-up (rather than being skipped): a server that
silently lacks an object answers NOT_FOUND for it at run time, far from the cause.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from client.convert import axis_to_proto, pose_to_proto
from client.stubs import pose_estimator_pb2 as pb
from model.data.objects import MODELS_INFO, ObjectModel, load_models, model_filename, read_models_info
from model.data.shape_symmetry import NearSymmetries, cached_near_symmetries
from model.inference.types import ObjectCloud

from server.settings import ConfigError


@dataclass(frozen=True)
class ServedObject:
    model: ObjectModel
    cloud: ObjectCloud
    near: NearSymmetries

    def info(self) -> pb.ObjectInfo:
        m, near = self.model, self.near
        return pb.ObjectInfo(
            object_id=m.obj_id, name=m.name, diameter=m.diameter, symmetric=m.symmetric,
            bbox_min=m.bbox_min.tolist(), bbox_size=m.bbox_size.tolist(), cloud_points=len(self.cloud.points),
            near_symmetries=pb.NearSymmetries(
                turns=[pose_to_proto(T[:3, :3], T[:3, 3]) for T in near.turns],
                displacement=[d / 1000 for d in near.displacement_mm], free_axis=axis_to_proto(near.free_axis),
                free_axis_displacement=(near.free_axis_displacement_mm or 0.0) / 1000,
                tolerance=near.tolerance_mm / 1000),
        )


def load_objects(folder: str | Path, cloud_points: int,
                 symmetries: tuple[tuple[Path, ...], Path | None] = ((), None)) -> dict[int, ServedObject]:
    """Every object of the folder, keyed by id, with at most ``cloud_points`` surface samples and
    its near-symmetries, read from or saved to ``symmetries`` (:func:`~model.inference.latent_cache.symmetry_folders`; found
    anew where both are empty). A mesh that gives none (flat, a handful of triangles) is logged
    and served without (:func:`~model.data.shape_symmetry.near_symmetries_or_none`).

    Raises ConfigError when the folder is missing, malformed or empty, or when any object's mesh
    cannot be read (naming the object and its file).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"objects: {folder} is not a folder (expected a BOP models folder)")
    info_path = folder / MODELS_INFO
    if not info_path.is_file():
        raise ConfigError(f"objects: {folder} is not a BOP models folder: {MODELS_INFO} is missing")
    try:
        ids = sorted(read_models_info(info_path))
    except (OSError, ValueError) as e:
        raise ConfigError(f"objects: {info_path}: {e}") from e
    if not ids:
        raise ConfigError(f"objects: {folder} lists no objects in its {MODELS_INFO}")
    served = {}
    for obj_id in ids:
        try:
            model = load_models(folder, [obj_id])[obj_id]
            near = cached_near_symmetries(model, *symmetries)
            served[obj_id] = ServedObject(model, ObjectCloud.of(model, cloud_points, near), near)
        except Exception as e:  # trimesh's parsers fail in many ways (KeyError, struct.error, ...)
            raise ConfigError(f"objects: object {obj_id} ({folder / model_filename(obj_id)}) cannot be loaded: "
                              f"{type(e).__name__}: {e}") from e
    return served
