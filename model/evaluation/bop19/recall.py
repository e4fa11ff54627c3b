"""BOP19's recalls of a results CSV: its estimates matched greedily to the valid ground-truth
instances of each target, at every threshold of each error, and the average recall AR."""
from __future__ import annotations

import csv
import time
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model.evaluation.bop19.errors import MSPD_WIDTH, VSD_TAUS, mspd, mssd, projections_overlap, ray_lengths, vsd
from model.evaluation.bop19.split import NEAR, TARGETS_FILE, Split, SplitImage, Target, posed_depths, split_targets
from model.evaluation.raster import window_of

VSD_THRESHOLDS = np.arange(1, 11) * 0.05  # on the VSD error itself
MSSD_THRESHOLDS = np.arange(1, 11) * 0.05  # × diameter
MSPD_THRESHOLDS = np.arange(1, 11) * 5.0  # px, for a 640 px wide image


@dataclass(frozen=True)
class Estimate:
    """One row of a BOP results CSV: ``R (3, 3)``, ``t (3,)`` mm; a higher score ranks first."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray


def read_estimates(path: Path | str) -> list[Estimate]:
    """The rows of a BOP results CSV (``scene_id,im_id,obj_id,score,R,t,time``; R row-major, t mm)."""
    path = Path(path)
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    try:
        return [Estimate(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), float(r["score"]),
                         np.array(r["R"].split(), dtype=np.float64).reshape(3, 3),
                         np.array(r["t"].split(), dtype=np.float64).reshape(3)) for r in rows]
    except (KeyError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}: not a BOP results CSV ({e})") from None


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


def score(root: Path | str, split: str, estimates: Iterable[Estimate], targets: Sequence[Target] | None = None,
          keep_errors: bool = False) -> Scores:
    """BOP19 recalls of ``estimates`` on the targets of a BOP split (``root/split``).

    ``targets``: None takes :func:`split_targets`. ``keep_errors`` keeps every target's errors
    (``{"vsd": (E, T, G), "mssd": (E, 1, G), "mspd": (E, 1, G)}``) in ``Scores.errors``."""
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
                           (0, 0, width, height), NEAR)
        windows += [window, window]
        renders += [(m, R_e, t_e), (m, R_g, t_g)]
        rendered.append((obj_id, ei, gi, m.diameter, window))
    layers = posed_depths(renders, windows, K)
    for j, (obj_id, ei, gi, diameter, window) in enumerate(rendered):
        x0, y0, x1, y1 = window
        rays = ray_lengths(window, K)
        out[obj_id][0]["vsd"][ei, :, gi] = vsd(depth[y0:y1, x0:x1] * rays, layers[2 * j] * rays,
                                               layers[2 * j + 1] * rays, diameter)
    return out
