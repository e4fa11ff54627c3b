"""The objects a server estimates: a BOP models folder, loaded once, with the surface samples
the model sees of each object.

Any object that cannot be loaded stops start-up (rather than being skipped): a server that
silently lacks an object answers NOT_FOUND for it at run time, far from the cause.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from client.stubs import pose_estimator_pb2 as pb
from model.data.objects import MODELS_INFO, ObjectModel, load_models, model_filename, read_models_info
from model.inference.types import ObjectCloud

from server.settings import ConfigError


@dataclass(frozen=True)
class ServedObject:
    model: ObjectModel
    cloud: ObjectCloud

    def info(self) -> pb.ObjectInfo:
        m = self.model
        return pb.ObjectInfo(
            object_id=m.obj_id, name=m.name, diameter=m.diameter, symmetric=m.symmetric,
            bbox_min=m.bbox_min.tolist(), bbox_size=m.bbox_size.tolist(), cloud_points=len(self.cloud.points),
        )


def load_objects(folder: str | Path, cloud_points: int) -> dict[int, ServedObject]:
    """Every object of the folder, keyed by id, with at most ``cloud_points`` surface samples.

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
            served[obj_id] = ServedObject(model, ObjectCloud.of(model, cloud_points))
        except Exception as e:  # trimesh's parsers fail in many ways (KeyError, struct.error, ...)
            raise ConfigError(f"objects: object {obj_id} ({folder / model_filename(obj_id)}) cannot be loaded: "
                              f"{type(e).__name__}: {e}") from e
    return served
