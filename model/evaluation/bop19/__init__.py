"""BOP19 pose scores: VSD, MSSD and MSPD errors, their recalls and the average recall AR.

The definitions are the BOP leaderboard's (Hodaň et al., ECCVW 2020; bop_toolkit's
``eval_bop19_pose.py``; ``research/bop19.md``); the code is this project's own. Lengths are in
millimetres, as in BOP's files; poses map model to camera, x_cam = R x + t.

- **VSD** (visible surface discrepancy, δ = 15 mm, τ ∈ {0.05, …, 0.50} × diameter): the
  fraction of the visible surface of the estimate and the ground truth (masks from the test
  depth, "bop19" rule) where the two rendered *distances* (along the ray, not z) differ by
  τ or more, or only one of them is visible.
- **MSSD**: the largest distance between a model vertex at the estimate and the same vertex at
  the ground truth turned by the object's symmetry, minimised over its symmetries.
- **MSPD**: the same in pixels, after projection by K, × 640 / image width.
- **Recall** at a threshold: estimates taken per image and object in decreasing score, each
  matched to the not-yet-matched valid ground-truth instance it has the smallest error to, if
  that error is below the threshold; the matched valid instances over all valid instances of
  the dataset. AR_VSD averages 100 (τ, θ) pairs, AR_MSSD and AR_MSPD 10 thresholds each;
  **AR** is their mean.

Only targets (``test_targets_bop19.json``: scene, image, object, ``inst_count``) are scored: per
target the ``inst_count`` estimates of the highest score, against the ``inst_count`` most visible
ground-truth instances of the object (``visib_fract`` of ``scene_gt_info.json``, or measured here
as bop_toolkit's ``calc_gt_info`` does where that file is missing).

Example:
    >>> pts = np.array([[50.0, 0, 0], [-50.0, 0, 0], [0, 20.0, 0]])
    >>> I, t = np.eye(3), np.array([0, 0, 500.0])
    >>> mssd(I, t + [10.0, 0, 0], I, t, pts, np.eye(4)[None])  # a pure shift moves every vertex alike
    10.0
"""
from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from model.data.objects import MODELS_INFO, expand_symmetries, model_filename, read_models_info
from model.evaluation.raster import render_depths, window_of

VSD_DELTA = 15.0  # mm: the visibility tolerance of BOP19 (5 for ITODD, which this project does not use)
VSD_TAUS = np.arange(1, 11) * 0.05  # misalignment tolerances, × diameter
VSD_THRESHOLDS = np.arange(1, 11) * 0.05  # on the VSD error itself
MSSD_THRESHOLDS = np.arange(1, 11) * 0.05  # × diameter
MSPD_THRESHOLDS = np.arange(1, 11) * 5.0  # px, for a 640 px wide image
MSPD_WIDTH = 640.0
# × diameter: a point half the diameter from the axis travels at most this between sampled
# continuous rotations (bop_toolkit's max_sym_disc_step, whose ⌈π / step⌉ samples these are: a
# rule of the mesh's own farthest point gave object 1 of YCB-V another MSPD at one threshold).
SYMMETRY_STEP = 0.01
MIN_TARGET_VISIB = 0.1  # bop_toolkit's enumerate_test_targets, for splits without a targets file
TARGETS_FILE = "test_targets_bop19.json"
# A symmetry's rotation is taken as orthonormal within this (models_info.json rounds to ~6 digits).
_ORTHONORMAL_TOL = 1e-3
# mm: renderings leave out triangles closer to the camera than this (see model.evaluation.raster).
_NEAR = 10.0
# Symmetries per block of the MSSD/MSPD search: (block, vertices, 3) float64 stays ~20 MB.
_SYMMETRY_BLOCK = 96


# ------------------------------------------------------------------------------------ symmetries


def discrete_symmetry(flat: Sequence[float], diameter: float, where: str) -> np.ndarray:
    """One ``symmetries_discrete`` entry (16 numbers, row-major ``[R | t; 0 0 0 1]``, t in mm) as a
    checked (4, 4) rigid transform. ``where`` names it in errors, e.g. ``"obj 5:
    symmetries_discrete[1]"``; raises ValueError if it is not a rotation and a translation within
    the diameter (an object turned onto itself cannot move farther)."""
    try:
        T = np.asarray(flat, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected 16 numbers, got {flat!r}") from None
    if T.size != 16 or not np.isfinite(T).all():
        raise ValueError(f"{where}: expected 16 finite numbers, got {T.size}")
    T = T.reshape(4, 4)
    if not np.allclose(T[3], [0, 0, 0, 1], atol=_ORTHONORMAL_TOL):
        raise ValueError(f"{where}: bottom row {T[3].tolist()} is not [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _ORTHONORMAL_TOL:
        raise ValueError(f"{where}: rotation not orthonormal")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{where}: rotation is a reflection (det {np.linalg.det(R):.3f})")
    if np.linalg.norm(T[:3, 3]) > diameter:
        raise ValueError(f"{where}: translation {np.linalg.norm(T[:3, 3]):.1f} mm is larger than the "
                         f"diameter {diameter:.1f} mm")
    out = T.copy()
    out[3] = [0, 0, 0, 1]
    return out


def continuous_symmetry(axis: Sequence[float], offset: Sequence[float], where: str) -> tuple[np.ndarray, np.ndarray]:
    """One ``symmetries_continuous`` entry as a checked ``(unit axis (3,), offset (3,) mm)``;
    ``where`` names it in errors."""
    axis = np.asarray(axis, dtype=np.float64).reshape(-1)
    offset = np.asarray(offset, dtype=np.float64).reshape(-1)
    if axis.size != 3 or not np.isfinite(axis).all() or np.linalg.norm(axis) == 0:
        raise ValueError(f"{where}: axis must be a non-zero 3-vector, got {axis.tolist()}")
    if offset.size != 3 or not np.isfinite(offset).all():
        raise ValueError(f"{where}: offset must be a 3-vector, got {offset.tolist()}")
    return axis / np.linalg.norm(axis), offset


def symmetries(info: dict, obj_id: int, step: float = SYMMETRY_STEP) -> np.ndarray:
    """Every symmetry transform of one object, identity first. ``info``: its ``models_info.json``
    entry (diameter and symmetries in mm). ``-> (S, 4, 4)``: each continuous rotation, sampled
    every 2π / ⌈π / step⌉ as bop_toolkit samples them, after each discrete symmetry (identity among
    both; :func:`~model.data.objects.expand_symmetries`). Raises ValueError naming the object and
    the field of a bad entry."""
    if "diameter" not in info:
        raise ValueError(f"obj {obj_id}: models_info has no 'diameter'")
    diameter = float(info["diameter"])
    discrete = [discrete_symmetry(flat, diameter, f"obj {obj_id}: symmetries_discrete[{i}]")
                for i, flat in enumerate(info.get("symmetries_discrete", []))]
    continuous = []
    for i, sym in enumerate(info.get("symmetries_continuous", [])):
        where = f"obj {obj_id}: symmetries_continuous[{i}]"
        if not isinstance(sym, dict) or "axis" not in sym or "offset" not in sym:
            raise ValueError(f"{where}: needs 'axis' and 'offset'")
        continuous.append(continuous_symmetry(sym["axis"], sym["offset"], where))
    return expand_symmetries(discrete, continuous, step)


# ---------------------------------------------------------------------------------------- errors


def mssd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray,
         syms: np.ndarray) -> float:
    """Maximum symmetry-aware surface distance, in the unit of ``points (V, 3)`` and ``t``.

    ``R_e, R_g (3, 3)``, ``t_e, t_g (3,)``, ``syms (S, 4, 4)`` with the identity among them.
    min over S of max over x of ‖(R_e x + t_e) − (R_g (S_R x + S_t) + t_g)‖."""
    # In the ground truth's model frame the GT side is S x, so one affine map per symmetry takes
    # x straight to the difference: (R_gᵀ R_e − S_R) x + R_gᵀ (t_e − t_g) − S_t.
    A = R_g.T @ R_e
    b = R_g.T @ (np.asarray(t_e, float) - np.asarray(t_g, float))

    def worst(x: np.ndarray, S: np.ndarray) -> np.ndarray:
        diff = _apply(x, A[None] - S[:, :3, :3], b[None] - S[:, :3, 3])
        return np.sqrt(np.einsum("vsi,vsi->vs", diff, diff).max(axis=0))

    return _min_over_symmetries(worst, points, syms)


def mspd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray,
         points: np.ndarray, syms: np.ndarray) -> float:
    """Maximum symmetry-aware projection distance in pixels (not yet scaled to a 640 px width).

    Shapes as :func:`mssd`; ``K (3, 3)``. min over S of max over x of
    ‖π(R_e x + t_e) − π(R_g (S_R x + S_t) + t_g)‖."""
    R_e, R_g, K = (np.asarray(a, dtype=np.float64) for a in (R_e, R_g, K))

    def worst(x: np.ndarray, S: np.ndarray) -> np.ndarray:
        est = project(x @ R_e.T + t_e, K)
        # K inside the map: the GT side's homogeneous pixel coordinates, (V, S, 3).
        gt = _apply(x, K @ R_g @ S[:, :3, :3], (S[:, :3, 3] @ R_g.T + t_g) @ K.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = gt[..., :2] / gt[..., 2:3] - est[:, None, :]
            out = np.sqrt(np.einsum("vsi,vsi->vs", d, d).max(axis=0))
        return np.nan_to_num(out, nan=np.inf)

    return _min_over_symmetries(worst, points, syms)


def _min_over_symmetries(worst, points: np.ndarray, syms: np.ndarray) -> float:
    """min over symmetries of ``worst(points, syms) -> (S,)`` (a max over the points), exactly,
    without evaluating every symmetry on every point: the max over every 16th point is a lower
    bound, so the symmetries are tried in the order of their bounds until the next bound is no
    better than the best exact value (a continuous symmetry has ~300 samples, of which a few
    come near the minimum)."""
    points = np.asarray(points, dtype=np.float64)
    if len(syms) <= _SYMMETRY_BLOCK // 16:
        return float(worst(points, syms).min())
    bound = np.concatenate([worst(points[::16], syms[s:s + _SYMMETRY_BLOCK])
                            for s in range(0, len(syms), _SYMMETRY_BLOCK)])
    order = np.argsort(bound, kind="stable")
    best = np.inf
    for s in range(0, len(order), 8):
        block = order[s:s + 8]
        if bound[block[0]] >= best:
            break
        best = min(best, float(worst(points, syms[block]).min()))
    return best


def _apply(points: np.ndarray, M: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``M[s] x + c[s]`` for every point and map. ``(V, 3), (S, 3, 3), (S, 3) -> (V, S, 3)``, as one
    matrix product (a batched 3 × 3 product per point would be ~10 times slower)."""
    S = len(M)
    return (points @ M.transpose(2, 0, 1).reshape(3, 3 * S)).reshape(len(points), S, 3) + c[None]


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates of camera-frame points. ``(..., 3), (3, 3) -> (..., 2)``; a point at
    z = 0 projects to inf, as it does for bop_toolkit."""
    p = points @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[..., :2] / p[..., 2:3]


def ray_lengths(window: Sequence[int], K: np.ndarray) -> np.ndarray:
    """Distance from the camera centre per unit of z-depth, for the pixels of ``window``
    ``[x0, y0, x1, y1)``: ``(y1 - y0, x1 - x0)``. Distance = depth × this (bop_toolkit's
    depth_im_to_dist_im, which takes fx, fy, cx, cy only)."""
    x0, y0, x1, y1 = (int(w) for w in window)
    u = (np.arange(x0, x1) - K[0, 2]) / K[0, 0]
    v = (np.arange(y0, y1) - K[1, 2]) / K[1, 1]
    return np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)


def visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float = VSD_DELTA) -> np.ndarray:
    """BOP19's visibility mask of a rendered model: where it renders and lies no more than
    ``delta`` behind the test surface, or the test depth is missing (a sensor hole hides
    nothing). ``(H, W), (H, W) -> (H, W) bool``, distances in mm, 0 = none."""
    return (dist_model > 0) & ((dist_model - dist_test <= delta) | (dist_test == 0))


def vsd(dist_test: np.ndarray, dist_est: np.ndarray, dist_gt: np.ndarray, diameter: float,
        taus: np.ndarray = VSD_TAUS, delta: float = VSD_DELTA) -> np.ndarray:
    """Visible surface discrepancy at each tolerance of ``taus (T,)`` (× diameter). ``-> (T,)``.

    Distance images ``(H, W)`` in mm (0 = none): the test depth's and the model's rendered at
    the estimate and at the ground truth, each alone. The estimate is also visible wherever it
    renders inside the ground truth's visible mask, so that an estimate is not blamed for the
    ground truth's own occluders."""
    v_gt = visible(dist_test, dist_gt, delta)
    v_est = visible(dist_test, dist_est, delta) | (v_gt & (dist_est > 0))
    union = int((v_gt | v_est).sum())
    if union == 0:
        return np.ones(len(taus))
    both = v_gt & v_est
    apart = np.abs(dist_gt[both] - dist_est[both]) / diameter
    only_one = union - int(both.sum())
    return (np.count_nonzero(apart[None, :] >= np.asarray(taus)[:, None], axis=1) + only_one) / union


def projections_overlap(t_e: np.ndarray, t_g: np.ndarray, radius: float) -> bool:
    """Whether the image discs of two spheres of ``radius`` at centres ``t_e, t_g (3,)`` (camera
    frame) may overlap; where they do not, VSD is 1 without rendering (bop_toolkit's shortcut)."""
    if t_e[2] <= 0 or t_g[2] <= 0:
        return False
    gap = np.linalg.norm(t_e[:2] / t_e[2] - t_g[:2] / t_g[2])
    return bool(gap < radius * (1.0 / t_e[2] + 1.0 / t_g[2]))


# ---------------------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Target:
    """One entry of test_targets_bop19.json: find ``inst_count`` instances of ``obj_id``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True)
class Estimate:
    """One row of a BOP results CSV: ``R (3, 3)``, ``t (3,)`` mm; a higher score ranks first."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray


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


def read_estimates(path: Path | str) -> list[Estimate]:
    """The rows of a BOP results CSV (``scene_id,im_id,obj_id,score,R,t,time``; R row-major, t mm)."""
    import csv

    path = Path(path)
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    try:
        return [Estimate(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), float(r["score"]),
                         np.array(r["R"].split(), dtype=np.float64).reshape(3, 3),
                         np.array(r["t"].split(), dtype=np.float64).reshape(3)) for r in rows]
    except (KeyError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}: not a BOP results CSV ({e})") from None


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


# ------------------------------------------------------------------------------------ visibility


def visib_fractions(depth_test: np.ndarray, K: np.ndarray, poses: Sequence[tuple[Model, np.ndarray, np.ndarray]],
                    delta: float = VSD_DELTA) -> np.ndarray:
    """``visib_fract`` of each ground-truth instance, as bop_toolkit's calc_gt_info measures it:
    the instance rendered alone, its silhouette counted on a canvas three times the image (so
    that parts outside the image count), visible where the bop19 rule holds against the test
    depth ``(H, W)`` mm. ``poses``: (model, R (3, 3), t (3,) mm) per instance. ``-> (G,)``,
    0 where nothing renders."""
    height, width = depth_test.shape
    canvas = [-width, -height, 2 * width, 2 * height]
    windows = [window_of(m.vertices @ np.asarray(R).T + np.asarray(t), K, canvas, _NEAR) for m, R, t in poses]
    dist_test = depth_test * ray_lengths((0, 0, width, height), K)
    out = np.zeros(len(poses))
    for i, (depth, (x0, y0, x1, y1)) in enumerate(zip(_posed(poses, windows, K), windows)):
        count_all = int((depth > 0).sum())
        # The part of the window inside the image, in image and in window coordinates.
        u0, v0, u1, v1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        if count_all == 0 or u1 <= u0 or v1 <= v0:
            continue
        inside = depth[v0 - y0:v1 - y0, u0 - x0:u1 - x0] * ray_lengths((u0, v0, u1, v1), K)
        out[i] = visible(dist_test[v0:v1, u0:u1], inside, delta).sum() / count_all
    return out


def _posed(poses: Sequence[tuple[Model, np.ndarray, np.ndarray]], windows: Sequence[np.ndarray],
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
                         np.stack(windows), K, near=_NEAR, closed=np.concatenate(closed))


# ---------------------------------------------------------------------------------------- recall


def greedy_match(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Which ground-truth instances the estimates match, at every threshold at once.

    errors: (E, N, G), estimate e (in decreasing score) against instance g under the errors of
    threshold n (VSD's differ by τ); invalid instances carry inf. thresholds: (N,).
    ``-> (N, G) bool``. Each estimate in turn takes the unmatched instance it has the smallest
    error to, if that error is below the threshold (ties: the first instance)."""
    E, N, G = errors.shape
    matched = np.zeros((N, G), dtype=bool)
    rows = np.arange(N)
    for e in range(E):
        cand = np.where(~matched & (errors[e] < thresholds[:, None]), errors[e], np.inf)
        best = cand.argmin(axis=1)
        ok = np.isfinite(cand[rows, best])
        matched[rows[ok], best[ok]] = True
    return matched


@dataclass
class Scores:
    """BOP19 recalls. ``recalls``: metric -> (thresholds,) recall over the dataset ("vsd" holds
    the 100 (τ, θ) pairs, τ-major); ``per_object``: obj_id -> the same per object; ``instances``:
    valid ground-truth instances (the denominator), overall and per object."""

    recalls: dict[str, np.ndarray]
    per_object: dict[int, dict[str, np.ndarray]]
    instances: int
    object_instances: dict[int, int]
    targets: int
    estimates: int
    targets_source: str = TARGETS_FILE
    seconds: float = 0.0
    errors: list[dict] = field(default_factory=list)

    @staticmethod
    def average(recalls: dict[str, np.ndarray]) -> dict[str, float]:
        ar = {f"ar_{k}": float(np.mean(recalls[k])) for k in ("vsd", "mssd", "mspd")}
        return {"ar": float(np.mean(list(ar.values()))), **ar}

    def as_dict(self) -> dict:
        """What summary.json holds under "bop19"."""
        return {
            **self.average(self.recalls),
            "targets": self.targets, "instances": self.instances, "estimates": self.estimates,
            "targets_source": self.targets_source, "seconds": round(self.seconds, 2),
            "per_object": {str(o): {**self.average(r), "instances": self.object_instances[o]}
                           for o, r in sorted(self.per_object.items())},
        }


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


def score(root: Path | str, split: str, estimates: Iterable[Estimate], targets: Sequence[Target] | None = None,
          keep_errors: bool = False) -> Scores:
    """BOP19 recalls of ``estimates`` on the targets of a BOP split (``root/split``).

    ``targets``: None takes :func:`split_targets`. ``keep_errors`` keeps every target's errors
    (``{"vsd": (E, T, G), "mssd": (E, 1, G), "mspd": (E, 1, G)}``) in ``Scores.errors``."""
    import time

    start = time.perf_counter()
    data = Split(root, split)
    source = "given"
    if targets is None:
        targets, source = split_targets(data)
    by_image: dict[tuple[int, int], list[Estimate]] = defaultdict(list)
    count = 0
    for e in estimates:
        by_image[(e.scene_id, e.im_id)].append(e)
        count += 1
    wanted: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in targets:
        wanted[(t.scene_id, t.im_id)][t.obj_id] = t.inst_count
    sizes = {"vsd": len(VSD_TAUS) * len(VSD_THRESHOLDS), "mssd": len(MSSD_THRESHOLDS), "mspd": len(MSPD_THRESHOLDS)}
    hits = {k: defaultdict(lambda n=n: np.zeros(n)) for k, n in sizes.items()}
    instances: dict[int, int] = defaultdict(int)
    kept: list[dict] = []
    for (scene_id, im_id), im_targets in sorted(wanted.items()):
        image = data.image(scene_id, im_id)
        # visib_fract only decides which instances are valid where an object has more of them
        # than the target asks for; elsewhere all are, and nothing needs measuring.
        crowded = any(image.obj_ids.count(o) > n for o, n in im_targets.items())
        valid = _valid_instances(image.obj_ids, im_targets, image.visib if crowded else None)
        for o in im_targets:
            instances[o] += int(sum(v for v, x in zip(valid, image.obj_ids) if x == o))
        ests = [e for e in by_image.get((scene_id, im_id), ()) if e.obj_id in im_targets]
        if not ests:
            continue
        for obj_id, (err, gt_ids) in _image_errors(ests, image, im_targets, valid).items():
            for k in sizes:
                hits[k][obj_id] += greedy_match(*_for_thresholds(k, err[k]))[:, valid[gt_ids]].sum(axis=1)
            if keep_errors:
                kept.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "gt_ids": gt_ids, **err})
    obj_ids = sorted(instances)

    def recall(k: str, objs: list[int]) -> np.ndarray:
        n = sum(instances[o] for o in objs)
        tp = sum((hits[k][o] for o in objs), np.zeros(sizes[k]))
        return tp / n if n else np.zeros(sizes[k])

    return Scores(
        recalls={k: recall(k, obj_ids) for k in sizes},
        per_object={o: {k: recall(k, [o]) for k in sizes} for o in obj_ids},
        instances=sum(instances.values()), object_instances=dict(instances), targets=len(targets),
        estimates=count, targets_source=source, seconds=time.perf_counter() - start, errors=kept,
    )


def _for_thresholds(metric: str, err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E, N, G) errors and (N,) thresholds of one metric: VSD's (E, T, G) errors repeated for
    each θ of each τ; MSSD (in diameters) and MSPD (in 640 px pixels) shared by every threshold."""
    if metric == "vsd":
        return np.repeat(err, len(VSD_THRESHOLDS), axis=1), np.tile(VSD_THRESHOLDS, len(VSD_TAUS))
    thresholds = MSSD_THRESHOLDS if metric == "mssd" else MSPD_THRESHOLDS
    return np.repeat(err, len(thresholds), axis=1), thresholds


def _valid_instances(obj_ids: list[int], im_targets: dict[int, int], visib: np.ndarray | None) -> np.ndarray:
    """(G,) bool: for each target object its ``inst_count`` most visible instances (the first
    ones on ties), nothing of other objects. ``visib`` may be None where no object has more
    instances than its count, so that all of them are valid."""
    valid = np.zeros(len(obj_ids), dtype=bool)
    left = dict(im_targets)
    order = range(len(obj_ids)) if visib is None else np.argsort(-np.asarray(visib), kind="stable")
    for i in order:
        if left.get(obj_ids[i], 0) > 0:
            valid[i] = True
            left[obj_ids[i]] -= 1
    return valid


def _image_errors(ests: list[Estimate], image: SplitImage, im_targets: dict[int, int], valid: np.ndarray) -> dict:
    """Per target object of one image: ``({"vsd": (E, T, G), "mssd": (E, 1, G), "mspd": (E, 1, G)},
    gt_ids (G,))`` for its ``inst_count`` best-scored estimates (in decreasing score; ties keep
    the results' order) against its instances. Invalid instances keep inf, so that no estimate
    is matched to them; MSSD is in diameters, MSPD in pixels of a 640 px wide image."""
    out = {}
    pairs = []  # (obj, estimate index, instance index, model, R_e, t_e, R_g, t_g)
    for obj_id, count in im_targets.items():
        mine = sorted((e for e in ests if e.obj_id == obj_id), key=lambda e: -e.score)[:count]
        gt_ids = [i for i, o in enumerate(image.obj_ids) if o == obj_id]
        if not mine or not gt_ids:
            continue
        m = image.split.model(obj_id)
        out[obj_id] = ({"vsd": np.full((len(mine), len(VSD_TAUS), len(gt_ids)), np.inf),
                        "mssd": np.full((len(mine), 1, len(gt_ids)), np.inf),
                        "mspd": np.full((len(mine), 1, len(gt_ids)), np.inf)}, np.array(gt_ids))
        pairs += [(obj_id, ei, gi, m, e.R, e.t, image.R[g], image.t[g])
                  for ei, e in enumerate(mine) for gi, g in enumerate(gt_ids) if valid[g]]
    if not pairs:
        return out
    depth, K = image.depth, image.K
    height, width = depth.shape
    renders, windows, rendered = [], [], []
    for obj_id, ei, gi, m, R_e, t_e, R_g, t_g in pairs:
        err = out[obj_id][0]
        if np.linalg.norm(t_e - t_g) < m.diameter:  # farther apart, some vertex moves a diameter
            err["mssd"][ei, 0, gi] = mssd(R_e, t_e, R_g, t_g, m.vertices, m.syms) / m.diameter
        err["mspd"][ei, 0, gi] = mspd(R_e, t_e, R_g, t_g, K, m.vertices, m.syms) * MSPD_WIDTH / width
        if not projections_overlap(t_e, t_g, m.diameter / 2):
            err["vsd"][ei, :, gi] = 1.0
            continue
        # Both renderings share the window that holds either, so the masks compare pixel for pixel.
        window = window_of(np.concatenate([m.vertices @ R_e.T + t_e, m.vertices @ R_g.T + t_g]), K,
                           (0, 0, width, height), _NEAR)
        windows += [window, window]
        renders += [(m, R_e, t_e), (m, R_g, t_g)]
        rendered.append((obj_id, ei, gi, m.diameter, window))
    layers = _posed(renders, windows, K)
    for j, (obj_id, ei, gi, diameter, window) in enumerate(rendered):
        x0, y0, x1, y1 = window
        rays = ray_lengths(window, K)
        out[obj_id][0]["vsd"][ei, :, gi] = vsd(depth[y0:y1, x0:x1] * rays, layers[2 * j] * rays,
                                               layers[2 * j + 1] * rays, diameter)
    return out


def _R(gt: dict) -> np.ndarray:
    return np.asarray(gt["cam_R_m2c"], dtype=np.float64).reshape(3, 3)


def _t(gt: dict) -> np.ndarray:
    return np.asarray(gt["cam_t_m2c"], dtype=np.float64).reshape(3)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise ValueError(f"{path} is missing")
    return {int(k): v for k, v in json.loads(path.read_text()).items()}
