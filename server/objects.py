"""The objects a server estimates: a BOP models folder, loaded once, with the surface samples
the model sees of each object."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from client.stubs import pose_estimator_pb2 as pb
from model.data.objects import ObjectModel, load_models, object_cloud
from model.engine import ObjectCloud

from .config import ConfigError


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

    Raises ConfigError when the folder is missing, malformed or empty.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"objects: {folder} is not a folder (expected a BOP models folder)")
    try:
        models = load_models(folder)
    except ValueError as e:
        raise ConfigError(f"objects: {e}") from e
    if not models:
        raise ConfigError(f"objects: {folder} lists no objects in its models_info.json")
    served = {}
    for obj_id, model in models.items():
        points, normals = object_cloud(model, cloud_points)
        served[obj_id] = ServedObject(model, ObjectCloud(points=points, normals=normals))
    return served
