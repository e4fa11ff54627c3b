"""The classical registration baseline: FPFH features, RANSAC on their matches, point-to-plane ICP.

What a user would run without any training (its figures are in docs/evaluation.md): Open3D's
global registration pipeline between the observed cloud of one target (the cleaned cloud the
learned model gets, :func:`model.inference.clean.observed_cloud`) and the object's full surface
sample (:func:`model.data.objects.object_cloud`, with the mesh's outward face normals), both
downsampled on a voxel grid of ``voxel`` × the object's diameter:

1. normals of the observed cloud from its neighbours within 2 voxels, turned towards the camera
   (the object's outward side); the model's are the mesh's, averaged per voxel;
2. FPFH features within 5 voxels (at most 100 neighbours);
3. RANSAC on the features' matches (3 per hypothesis, mutual matches only), kept where the
   matched edges agree in length to 10 % and the matched points lie within 1.5 voxels, all
   100,000 iterations (confidence 1: Open3D's early stop quits after a few draws on a wrong pose
   that has many inliers); on one thread (``ransac_threads``), seeded with ``seed`` before every
   target (``o3d.utility.random.seed``), so a run repeats;
4. point-to-plane ICP of the observed cloud (downsampled at half a voxel) onto the model cloud,
   from the RANSAC pose, at 1.5 voxels then at 0.5 voxel of correspondence distance.

The observed cloud is registered onto the model (a part onto the whole), and the pose is the
inverse of that transform. Each target gets one estimate; its fit residual (the mean distance of
the observed points to the posed model cloud, each capped at 0.1 × the diameter, in metres, as
:mod:`model.inference.residual` caps it) is its ranking key, so every selection rule picks it and
results.csv's score is 1 / (1 + residual).

:class:`ClassicalEstimator` answers :func:`model.evaluation.run.run_evaluation` as a
:class:`~model.inference.estimator.PoseEstimator` does (``estimate_batch``, ``prepare``, ``config.cloud``),
so ``particlepose evaluate --method classical`` (:func:`model.evaluation.run.run_classical`) scores
it exactly as it scores the learned model: ACC-0.1 under ADD(-S), the figure up to the shapes'
symmetries, results.csv and BOP19's AR, and the seconds per target (each image's wall time over
its targets; the model's features are computed once per object beforehand, as the learned
model's latent tables are).

Open3D is an optional dependency (``pip install .[baseline]``), imported when first needed.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from model.inference.types import EstimationRequest, EstimationResult, Hypothesis, ObjectCloud

INSTALL_HINT = "the classical baseline needs Open3D: pip install .[baseline] (open3d==0.20.0)"


def open3d():
    """The open3d module, or an ImportError that says how to install it."""
    try:
        import open3d as o3d
    except ImportError as e:  # also a missing shared library (libusb-1.0) under open3d
        raise ImportError(f"{INSTALL_HINT}; importing open3d failed: {e}") from e
    return o3d


@dataclass(frozen=True)
class ClassicalConfig:
    """Lengths in object diameters (``voxel``) or in voxels (the rest)."""

    voxel: float = 0.05  # grid of the features and RANSAC: diameter / 20
    model_points: int = 8192  # surface samples of the model cloud (object_cloud)
    normal_radius: float = 2.0
    normal_neighbours: int = 30
    feature_radius: float = 5.0
    feature_neighbours: int = 100
    mutual_filter: bool = True
    ransac_distance: float = 1.5  # inlier distance, and the distance checker's
    edge_length: float = 0.9  # CorrespondenceCheckerBasedOnEdgeLength's similarity
    ransac_iterations: int = 100_000
    # 1.0: every iteration runs. Open3D stops once log(1 - confidence) / log(1 - fitness³) draws
    # are done, fitness being the best pose's share of inliers; a wrong pose of a partial view
    # often has 80 % of them within 1.5 voxels, which stops it after about 10 draws.
    ransac_confidence: float = 1.0
    ransac_threads: int = 1  # 0: Open3D's default (every core)
    icp_voxel: float = 0.5  # the observed cloud's grid for ICP
    icp_distances: tuple[float, ...] = (1.5, 0.5)  # one ICP run per distance, coarse to fine
    icp_iterations: int = 30
    residual_cap: float = 0.1  # diameters
    min_points: int = 6  # fewer observed voxels than this: no RANSAC, the centroids' offset instead

    def __post_init__(self):
        for name in ("voxel", "normal_radius", "feature_radius", "ransac_distance", "icp_voxel", "residual_cap"):
            if not getattr(self, name) > 0:
                raise ValueError(f"classical: {name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.edge_length < 1:
            raise ValueError(f"classical: edge_length must be in (0, 1), got {self.edge_length}")
        if not 0 < self.ransac_confidence <= 1:
            raise ValueError(f"classical: ransac_confidence must be in (0, 1], got {self.ransac_confidence}")
        if self.ransac_threads < 0:
            raise ValueError(f"classical: ransac_threads must be ≥ 0, got {self.ransac_threads}")
        if not self.icp_distances or min(self.icp_distances) <= 0:
            raise ValueError(f"classical: icp_distances must be positive, got {self.icp_distances}")


@dataclass
class ModelFeatures:
    """What registration needs of one object, computed once: the model cloud (object frame, m)
    with normals, its voxel-downsampled copy with FPFH features, and a tree for the residual."""

    diameter: float
    cloud: object  # open3d.geometry.PointCloud, the whole sample
    down: object  # open3d.geometry.PointCloud, downsampled
    features: object  # open3d.pipelines.registration.Feature of ``down``
    tree: cKDTree


def cloud_diameter(points: np.ndarray) -> float:
    """Largest distance between two points (over the convex hull's vertices). ``(M, 3) -> float``."""
    try:
        points = points[ConvexHull(points).vertices]
    except (QhullError, ValueError):  # flat or tiny: every point
        pass
    d = points[:, None, :] - points[None, :, :]
    return float(np.sqrt(np.einsum("ijk,ijk->ij", d, d).max()))


def model_features(obj: ObjectCloud, config: ClassicalConfig = ClassicalConfig()) -> ModelFeatures:
    o3d = open3d()
    reg = o3d.pipelines.registration
    points = np.asarray(obj.points, dtype=np.float64)
    diameter = cloud_diameter(points)
    voxel = config.voxel * diameter
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(obj.normals, dtype=np.float64))
    down = cloud.voxel_down_sample(voxel)
    down.normalize_normals()
    features = reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius * voxel,
                                                   max_nn=config.feature_neighbours))
    return ModelFeatures(diameter, cloud, down, features, cKDTree(points))


@dataclass
class Registration:
    """``T (4, 4)``: observed (camera frame) -> model frame; the pose is its inverse."""

    T: np.ndarray
    ransac_fitness: float
    icp_fitness: float
    residual: float  # m
    stages: dict[str, float]


def register(observed: np.ndarray, model: ModelFeatures, config: ClassicalConfig = ClassicalConfig(),
             seed: int = 0) -> Registration:
    """Register an observed cloud ``(P, 3)`` m (camera frame) onto a model's features."""
    o3d = open3d()
    reg = o3d.pipelines.registration
    stages: dict[str, float] = {}
    start = time.perf_counter()
    voxel = config.voxel * model.diameter
    observed = np.asarray(observed, dtype=np.float64)
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(observed))
    down = scene.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius * voxel,
                                                               max_nn=config.normal_neighbours))
    down.orient_normals_towards_camera_location(np.zeros(3))
    # Where the cloud is too small for features, or RANSAC finds nothing, ICP starts from the
    # offset of the centroids, unturned.
    T = np.eye(4)
    T[:3, 3] = np.asarray(model.cloud.get_center()) - observed.mean(axis=0)
    ransac_fitness = 0.0
    if len(down.points) >= config.min_points:
        features = reg.compute_fpfh_feature(
            down, o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius * voxel,
                                                       max_nn=config.feature_neighbours))
        stages["features"] = time.perf_counter() - start
        start = time.perf_counter()
        distance = config.ransac_distance * voxel
        # Threads share Open3D's seeded draws in an order that varies: with the early stop on
        # (confidence < 1), two runs on 2 threads kept different poses for 1 of 30 targets.
        # One thread repeats whatever the criteria.
        threads = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(config.ransac_threads)
        try:
            o3d.utility.random.seed(int(seed))
            found = reg.registration_ransac_based_on_feature_matching(
                down, model.down, features, model.features, config.mutual_filter, distance,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(config.edge_length),
                 reg.CorrespondenceCheckerBasedOnDistance(distance)],
                reg.RANSACConvergenceCriteria(config.ransac_iterations, config.ransac_confidence))
        finally:
            o3d.utility.set_max_threads(threads)
        stages["ransac"] = time.perf_counter() - start
        if found.fitness > 0:
            T, ransac_fitness = np.asarray(found.transformation).copy(), float(found.fitness)
    start = time.perf_counter()
    fine = scene.voxel_down_sample(config.icp_voxel * voxel)
    icp_fitness = 0.0
    for d in config.icp_distances:
        refined = reg.registration_icp(fine, model.cloud, d * voxel, T, reg.TransformationEstimationPointToPlane(),
                                       reg.ICPConvergenceCriteria(max_iteration=config.icp_iterations))
        if refined.fitness > 0:  # no correspondence at all leaves the pose where it was
            T, icp_fitness = np.asarray(refined.transformation).copy(), float(refined.fitness)
    stages["icp"] = time.perf_counter() - start
    start = time.perf_counter()
    residual = fit_residual(observed, T, model, config)
    stages["ranking"] = time.perf_counter() - start
    return Registration(T, ransac_fitness, icp_fitness, residual, stages)


def fit_residual(observed: np.ndarray, T: np.ndarray, model: ModelFeatures,
                 config: ClassicalConfig = ClassicalConfig()) -> float:
    """Mean distance of the observed points, moved by ``T`` into the model frame, to the model
    cloud, each capped at ``residual_cap`` × the diameter. Metres."""
    moved = observed @ T[:3, :3].T + T[:3, 3]
    distance, _ = model.tree.query(moved, k=1, distance_upper_bound=config.residual_cap * model.diameter)
    return float(np.minimum(distance, config.residual_cap * model.diameter).mean())


class ClassicalEstimator:
    """The baseline behind the estimator interface :func:`model.evaluation.run.run_evaluation` uses:
    one hypothesis per request (particle 0), ranked by its fit residual. ``seed`` seeds RANSAC
    before every request."""

    def __init__(self, config: ClassicalConfig = ClassicalConfig(), seed: int = 0):
        o3d = open3d()  # fail now, with the install hint, rather than at the first target
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # not a warning per sparse target
        self.settings = config
        self.seed = seed
        self.config = SimpleNamespace(cloud=SimpleNamespace(object_points=config.model_points))
        self.verify = None
        # The model features per object: run_evaluation calls prepare() for each object before
        # timing an image where latent_cache is set, as it does for the learned model's tables.
        self.latent_cache: dict[str, ModelFeatures] = {}

    def _key(self, obj: ObjectCloud) -> str:
        return obj.source or str(hash(np.asarray(obj.points).tobytes()))

    def prepare(self, obj: ObjectCloud) -> ModelFeatures:
        key = self._key(obj)
        if key not in self.latent_cache:
            self.latent_cache[key] = model_features(obj, self.settings)
        return self.latent_cache[key]

    def estimate(self, request: EstimationRequest) -> EstimationResult:
        return self.estimate_batch([request])[0]

    def estimate_batch(self, requests: list[EstimationRequest]) -> list[EstimationResult]:
        """One registration per request, in turn. Every result carries the batch's summed stage
        times, as the requests of one sampler run share theirs."""
        out, stages = [], {}
        for request in requests:
            start = time.perf_counter()
            found = register(request.scene_points, self.prepare(request.obj), self.settings, self.seed)
            pose = np.linalg.inv(found.T)
            hyp = Hypothesis(R=pose[:3, :3].copy(), t=pose[:3, 3].copy(), score_key=found.residual,
                             score_norm=float("nan"), latent_distance=found.residual, rank_key=found.residual,
                             rank=1, particle=0, free_space_violation=None, fit_residual=found.residual)
            out.append(EstimationResult([hyp], request.params.selection, "fit_residual", 0,
                                        time.perf_counter() - start))
            for name, s in found.stages.items():
                stages[name] = stages.get(name, 0.0) + s
        for result in out:
            result.stage_seconds = dict(stages)
        return out
