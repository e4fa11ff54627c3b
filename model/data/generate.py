"""``particlepose make-dataset``: render a BOP-format dataset of the bundled objects.

Layout as BOP's lm: one scene per object (scene_id = obj_id), whose images all show that object
as the target, plus clutter (other bundled objects, annotated when visible) and occluders
(boxes and cylinders, never annotated). The models folder is copied to DATASET/models so the
dataset is self-contained, and DATASET/camera.json is written.

Every image has its own random generator seeded by (seed, split, obj_id, im_id), so an image
does not change when other objects or more images are added, and ``--workers`` processes, each
writing whole scenes, write the same files as one.

``--randomize`` draws per image what a deployment varies (:class:`Randomization`): the sensor
family and its noise level, the intrinsics and resolution, the distance, the backdrop, the
clutter and the occluders. Its ``--sensors`` and ``--backdrops`` choose the families drawn from,
so a split can hold one out of training (the held-out split uses ``--sensors tof --backdrops bin``,
which training never sees).
"""
from __future__ import annotations

import argparse
import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model.data import ASSETS, bop
from model.data.depth_render import Rendering, render
from model.data.objects import ObjectModel, load_models
from model.data.pointcloud import CameraIntrinsics
from model.data.scene import BACKDROPS, VIEWS, Scene, SceneConfig, sample_scene
from model.data.sensor import SENSOR_KINDS, Sensor, SensorNoise, apply_sensor, random_sensor

DEFAULT_OBJECTS = ASSETS / "objects"
SPLITS = ("train", "test")
# Scenes are redrawn until the target shows at least this much; after that many tries the
# target is rendered alone, so every image keeps an annotated target.
_SCENE_TRIES = 10
_NEAR_M = 0.1
# Common depth-camera resolutions (width, height), 640 × 480 to 1280 × 720.
RESOLUTIONS = ((640, 480), (848, 480), (960, 540), (1280, 720))


@dataclass(frozen=True)
class Randomization:
    """What ``--randomize`` draws per image, uniformly within each range."""

    sensors: tuple[str, ...] = ("structured_light", "stereo")
    backdrops: tuple[str, ...] = ("table", "wall", "none")
    fx_px: tuple[float, float] = (450.0, 1400.0)
    distance_m: tuple[float, float] = (0.3, 1.5)
    clutter: tuple[int, int] = (0, 5)
    occluders: tuple[int, int] = (0, 3)
    sphere_fraction: float = 0.2

    def draw(self, rng: np.random.Generator) -> tuple[SceneConfig, Sensor, CameraIntrinsics]:
        width, height = RESOLUTIONS[int(rng.integers(len(RESOLUTIONS)))]
        fx = float(rng.uniform(*self.fx_px))
        fy = fx * float(rng.uniform(0.99, 1.01))
        cx = width / 2.0 - 0.5 + float(rng.normal(0.0, 0.02 * width))
        cy = height / 2.0 - 0.5 + float(rng.normal(0.0, 0.02 * height))
        camera = CameraIntrinsics(fx, fy, cx, cy, width, height)
        scene = SceneConfig(
            views="sphere" if rng.random() < self.sphere_fraction else "hemisphere",
            distance_m=self.distance_m, elevation_deg=(5.0, 85.0), roll_deg=30.0,
            clutter=int(rng.integers(self.clutter[0], self.clutter[1] + 1)),
            occluders=int(rng.integers(self.occluders[0], self.occluders[1] + 1)),
            backdrop=self.backdrops[int(rng.integers(len(self.backdrops)))],
        )
        return scene, random_sensor(self.sensors, rng), camera


def add_arguments(parser: argparse.ArgumentParser) -> None:
    default_noise = SensorNoise()
    default_scene = SceneConfig()
    linemod = CameraIntrinsics.linemod()
    parser.add_argument("--objects", type=Path, default=DEFAULT_OBJECTS,
                        help="BOP models folder (default: the bundled assets/objects)")
    parser.add_argument("--out", type=Path, required=True, help="dataset root (BOP layout)")
    parser.add_argument("--split", choices=SPLITS, required=True)
    parser.add_argument("--images-per-object", type=int, required=True, metavar="N")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--obj-ids", type=int, nargs="+", metavar="ID", help="targets (default: all objects)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing scenes of this split")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes rendering scenes at once (the files are the same for any number)")

    views = parser.add_argument_group("scene")
    views.add_argument("--views", choices=VIEWS, default=default_scene.views,
                       help="hemisphere: upright objects on a table, camera above; sphere: free rotation")
    views.add_argument("--distance", type=float, nargs=2, default=default_scene.distance_m, metavar=("MIN", "MAX"),
                       help="camera-to-target distance in m (default: %(default)s)")
    views.add_argument("--elevation", type=float, nargs=2, default=default_scene.elevation_deg,
                       metavar=("MIN", "MAX"), help="hemisphere camera elevation in degrees (default: %(default)s)")
    views.add_argument("--roll", type=float, default=default_scene.roll_deg, help="max camera roll in degrees")
    views.add_argument("--clutter", type=int, default=default_scene.clutter, help="other bundled objects per image")
    views.add_argument("--occluders", type=int, default=default_scene.occluders, help="boxes/cylinders per image")
    views.add_argument("--table-radius", type=float, default=default_scene.table_radius_m, help="m (hemisphere)")
    views.add_argument("--min-target-visib", type=float, default=0.3,
                       help="redraw a scene until the target's visible fraction reaches this")

    rand = parser.add_argument_group("randomisation (per image; overrides the scene, sensor and camera flags)")
    rand.add_argument("--randomize", action="store_true",
                      help="draw sensor, noise level, intrinsics, resolution, distance, backdrop, clutter, occluders")
    rand.add_argument("--sensors", nargs="+", choices=SENSOR_KINDS, default=list(Randomization.sensors),
                      help="sensor families drawn from (default: %(default)s; tof is held out of training)")
    rand.add_argument("--backdrops", nargs="+", choices=BACKDROPS, default=list(Randomization.backdrops),
                      help="backdrops drawn from (default: %(default)s; bin is held out of training)")
    rand.add_argument("--occluder-range", type=int, nargs=2, default=Randomization.occluders, metavar=("MIN", "MAX"),
                      help="boxes/cylinders per image, drawn uniformly (default: %(default)s)")

    noise = parser.add_argument_group("depth sensor")
    noise.add_argument("--noise", choices=("kinect", "none"), default="kinect",
                       help="kinect: the model in model.data.sensor; none: exact depth")
    noise.add_argument("--noise-sigma", type=float, nargs=2, metavar=("BASE", "QUAD"),
                       default=(default_noise.sigma_base_m, default_noise.sigma_quadratic_per_m),
                       help="axial std = BASE + QUAD (z - 0.4)^2, in m")
    noise.add_argument("--disparity-steps", type=int, default=default_noise.disparity_steps_per_px,
                       help="disparity steps per px (0: no quantisation)")
    noise.add_argument("--baseline", type=float, default=default_noise.baseline_m, help="m")
    noise.add_argument("--edge-dropout", type=float, default=default_noise.edge_dropout,
                       help="probability of losing a pixel beside a depth edge")
    noise.add_argument("--grazing-cos", type=float, default=default_noise.grazing_cos,
                       help="pixels whose |cos incidence| is below this are missing")
    noise.add_argument("--random-dropout", type=float, default=default_noise.random_dropout)

    camera = parser.add_argument_group("camera (default: Linemod, 640x480)")
    camera.add_argument("--fx", type=float, default=linemod.fx)
    camera.add_argument("--fy", type=float, default=linemod.fy)
    camera.add_argument("--cx", type=float, default=linemod.cx)
    camera.add_argument("--cy", type=float, default=linemod.cy)
    camera.add_argument("--width", type=int, default=linemod.width)
    camera.add_argument("--height", type=int, default=linemod.height)
    camera.add_argument("--depth-scale", type=float, default=1.0, help="mm per depth PNG unit (Linemod: 1.0)")


def make_dataset(argv: list[str]) -> int:
    """``particlepose make-dataset`` with the command line's arguments ``argv``, for callers
    inside the package (``fit``), which sits below the command line."""
    parser = argparse.ArgumentParser(prog="particlepose make-dataset")
    add_arguments(parser)
    return run(parser.parse_args(argv))


@dataclass(frozen=True)
class _Job:
    """What every scene of one ``make-dataset`` run shares."""

    root: Path
    split: str
    images_per_object: int
    seed: int
    depth_scale: float
    min_target_visib: float
    models: dict[int, ObjectModel]
    config: SceneConfig
    noise: SensorNoise | None
    intrinsics: CameraIntrinsics
    randomization: Randomization | None

    def write_scene(self, obj_id: int, progress: tqdm | None = None) -> int:
        """Render scene ``obj_id`` (its target's images) and return how many were written."""
        writer = bop.SceneWriter(bop.scene_dir(self.root, self.split, obj_id))
        others = [m for i, m in self.models.items() if i != obj_id]
        for im_id in range(self.images_per_object):
            rng = np.random.default_rng([self.seed, SPLITS.index(self.split), obj_id, im_id])
            scene_config, sensor, camera = (self.config, self.noise, self.intrinsics) if self.randomization is None \
                else self.randomization.draw(rng)
            write_image(writer, im_id, self.models[obj_id], others, scene_config, sensor, camera,
                        self.depth_scale, self.min_target_visib, rng)
            if progress is not None:
                progress.update()
        writer.close()
        return self.images_per_object


_WORKER_JOB: list[_Job] = []


def _start_worker(job: _Job) -> None:
    _WORKER_JOB.append(job)


def _worker_scene(obj_id: int) -> int:
    return _WORKER_JOB[0].write_scene(obj_id)


def run(args: argparse.Namespace) -> int:
    if args.images_per_object <= 0:
        raise ValueError(f"--images-per-object must be > 0, got {args.images_per_object}")
    if args.workers < 1:
        raise ValueError(f"--workers must be ≥ 1, got {args.workers}")
    low, high = args.occluder_range
    if not 0 <= low <= high:
        raise ValueError(f"--occluder-range must be 0 ≤ MIN ≤ MAX, got {low} {high}")
    intrinsics = CameraIntrinsics(args.fx, args.fy, args.cx, args.cy, args.width, args.height)
    config = SceneConfig(
        views=args.views, distance_m=tuple(args.distance), elevation_deg=tuple(args.elevation),
        roll_deg=args.roll, clutter=args.clutter, occluders=args.occluders, table_radius_m=args.table_radius,
    )
    noise = None if args.noise == "none" else SensorNoise(
        sigma_base_m=args.noise_sigma[0], sigma_quadratic_per_m=args.noise_sigma[1],
        disparity_steps_per_px=args.disparity_steps, baseline_m=args.baseline, edge_dropout=args.edge_dropout,
        grazing_cos=args.grazing_cos, random_dropout=args.random_dropout,
    )
    randomization = Randomization(sensors=tuple(args.sensors), backdrops=tuple(args.backdrops),
                                  occluders=tuple(args.occluder_range)) if args.randomize else None
    models = load_models(args.objects)
    target_ids = sorted(models) if args.obj_ids is None else sorted(set(args.obj_ids))
    missing = [i for i in target_ids if i not in models]
    if missing:
        raise ValueError(f"--obj-ids {missing} are not in {args.objects}")

    root = Path(args.out)
    _prepare_root(root, args.objects, intrinsics, args.depth_scale)
    for obj_id in target_ids:
        scene = bop.scene_dir(root, args.split, obj_id)
        if scene.exists():
            if not args.overwrite:
                raise ValueError(f"{scene} exists; pass --overwrite to replace it")
            shutil.rmtree(scene)

    job = _Job(root, args.split, args.images_per_object, args.seed, args.depth_scale, args.min_target_visib, models,
               config, noise, intrinsics, randomization)
    total = len(target_ids) * args.images_per_object
    workers = min(args.workers, len(target_ids))
    with tqdm(total=total, desc=f"make-dataset {args.split}", unit="img") as progress:
        if workers == 1:
            for obj_id in target_ids:
                job.write_scene(obj_id, progress)
        else:
            # Spawned, not forked: the parent may hold torch's thread pools.
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_start_worker, initargs=(job,)) as pool:
                for done in as_completed([pool.submit(_worker_scene, obj_id) for obj_id in target_ids]):
                    progress.update(done.result())
    print(f"wrote {total} images of {len(target_ids)} objects to {root / args.split}")
    return 0


def write_image(
    writer: bop.SceneWriter,
    im_id: int,
    target: ObjectModel,
    others: list[ObjectModel],
    config: SceneConfig,
    noise: Sensor | SensorNoise | None,
    intrinsics: CameraIntrinsics,
    depth_scale: float,
    min_target_visib: float,
    rng: np.random.Generator,
) -> None:
    """Draw, render, add sensor noise to and annotate one image, and hand it to the writer."""
    scene, view = draw_visible_scene(target, others, config, intrinsics, min_target_visib, rng)
    depth = view.depth if noise is None else apply_sensor(view.depth, view.normal, intrinsics, noise, rng)
    gts, infos, masks, masks_visib = [], [], [], []
    for index, placement in enumerate(scene.placements):
        if placement.obj_id is None:
            continue
        visible = view.visible_mask(index)
        px_visib = int(visible.sum())
        if px_visib == 0:
            continue
        coverage = view.coverage[index]
        gts.append(bop.GtInstance(obj_id=placement.obj_id, R=placement.R, t=placement.t))
        infos.append(bop.GtInfo(
            bbox_obj=coverage.bbox,
            bbox_visib=mask_bbox(visible),
            px_count_all=coverage.px_count_all,
            px_count_valid=int((coverage.mask & (depth > 0)).sum()),
            px_count_visib=px_visib,
            visib_fract=px_visib / coverage.px_count_all,
        ))
        masks.append(coverage.mask)
        masks_visib.append(visible)
    camera = bop.SceneCamera(K=intrinsics.K, depth_scale=depth_scale, R_w2c=scene.R_w2c, t_w2c=scene.t_w2c)
    writer.add_image(im_id, camera, depth, gts, infos, masks, masks_visib)


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """BOP's [x, y, w, h] of a (H, W) bool mask (w = max x - min x), or [-1, -1, -1, -1]."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return (-1, -1, -1, -1)
    return (int(cols[0]), int(rows[0]), int(cols[-1] - cols[0]), int(rows[-1] - rows[0]))


def draw_visible_scene(
    target: ObjectModel, others: list[ObjectModel], config: SceneConfig, intrinsics: CameraIntrinsics,
    min_target_visib: float, rng: np.random.Generator,
) -> tuple[Scene, Rendering]:
    """A random scene whose target shows at least ``min_target_visib`` of itself, rendered
    (noise-free); after a few failed draws, the target alone."""
    for _ in range(_SCENE_TRIES):
        scene = sample_scene(target, others, config, rng, near=_NEAR_M)
        view = render([p.posed() for p in scene.placements], intrinsics, plane=scene.plane, near=_NEAR_M)
        seen = view.coverage[0].px_count_all
        if seen and view.visible_mask(0).sum() / seen >= min_target_visib:
            return scene, view
    lone = Scene(placements=scene.placements[:1], plane=scene.plane, R_w2c=scene.R_w2c, t_w2c=scene.t_w2c)
    return lone, render([lone.placements[0].posed()], intrinsics, plane=lone.plane, near=_NEAR_M)


def _prepare_root(root: Path, objects: Path, intrinsics: CameraIntrinsics, depth_scale: float) -> None:
    """camera.json and a copy of the models folder; a second split must use the same camera."""
    root.mkdir(parents=True, exist_ok=True)
    camera_path = root / "camera.json"
    if camera_path.is_file():
        existing, existing_scale = bop.read_camera_json(camera_path)
        if existing != intrinsics or existing_scale != depth_scale:
            raise ValueError(f"{camera_path} describes another camera ({existing}, depth_scale {existing_scale})")
    else:
        bop.write_camera_json(camera_path, intrinsics, depth_scale)
    models = root / "models"
    if models.resolve() != Path(objects).resolve():
        shutil.copytree(objects, models, dirs_exist_ok=True)
