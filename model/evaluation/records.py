"""What an evaluation keeps of each target (``TargetResult``) and how it is written: the records of
finished images under ``targets/`` (:func:`save_records`, what ``--resume`` reads back) and the BOP
results CSV (``results.csv``, :func:`write_csv`; t in mm)."""
from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model.inference.modes import ModeConfig
from model.inference.refine import RefineConfig
from model.inference.selection import RULES as SELECTION_RULES
from model.inference.selection import rank_key
from model.inference.twins import below_seeds

# The rules a target's pick is reported for: the engine's, a single particle, and the oracle.
RULES = (*SELECTION_RULES, "single", "oracle")
MM = 1000.0  # metres to the millimetres of BOP's files
# How the engine of evaluate ranks its twins (model.inference.twins.below_seeds).
TWIN_BETTER, TWIN_VIOLATION = RefineConfig().twin_better, ModeConfig().violation


@dataclass
class TargetResult:
    """One target's particles as evaluated: their poses, ranking keys and errors against the truth."""

    scene_id: int
    im_id: int
    obj_id: int
    symmetric: bool
    errors: np.ndarray  # (P,) per particle, in diameters, particle order
    score_key: np.ndarray  # (P,) what the score rule ranks by (Hypothesis.score_key)
    latent: np.ndarray  # (P,) metres
    R: np.ndarray  # (P, 3, 3)
    t: np.ndarray  # (P, 3) metres
    seconds: float  # wall time of the image this target is in
    violation: np.ndarray | None = None  # (P,) free-space violation, when the ranking was verified
    verify_weight: float = 0.0
    stages: dict[str, float] = field(default_factory=dict)  # the image's wall time by stage (EstimationResult)
    # (P,) the errors up to the shape's own symmetries (model.data.shape_symmetry): a box turned by 180°
    # casts the same depth, which ADD counts as a miss where the object is not declared symmetric
    shape_errors: np.ndarray | None = None
    # (P,) the fit residual (model.inference.residual), metres; older records have none, and the
    # joint rule then ranks them by the model's two keys
    residual: np.ndarray | None = None
    # Share of the cloud the second look left out (EstimationResult.second_look_dropped): 0.0
    # where the first estimate stood, and in older records
    second_look_dropped: float = 0.0
    # (P,) the errors of each particle's pose turned about the shape's free axis, the smallest
    # every 10° (model.data.shape_symmetry.near_symmetries): None without a free axis, or in older records
    family_errors: np.ndarray | None = None
    # (P,) the errors up to the shape's near-symmetries, its free axis's turns included; None in older records
    near_errors: np.ndarray | None = None
    # (P,) the particle each one is a twin of (Hypothesis.twin_of), -1 for none; None in older records
    twin_of: np.ndarray | None = None

    @property
    def failed(self) -> bool:
        """No estimate was made (the mask left no point): every particle misses, none ranks first."""
        return not np.isfinite(self.score_key).any()

    def pick(self, rule: str) -> int:
        """Particle chosen by ``rule``, as the engine ranks it."""
        if self.failed:
            return 0
        if rule in SELECTION_RULES:
            return int(np.argmin(self.ranking_key(rule)))
        if rule == "single":
            return 0  # particles are i.i.d., so the first is a random one
        if rule == "oracle":
            return int(np.argmin(self.errors))
        raise ValueError(f"unknown rule {rule}")

    def shape_error(self, rule: str) -> float:
        """The error up to the shape's symmetries of the particle ``rule`` picks (the oracle picks
        by that error)."""
        shape = self.errors if self.shape_errors is None else self.shape_errors
        return float(shape.min() if rule == "oracle" else shape[self.pick(rule)])

    def near_error(self, rule: str) -> float:
        """The error up to the shape's near-symmetries of the particle ``rule`` picks (NaN in older
        records; the oracle picks by that error)."""
        if self.near_errors is None:
            return float("nan")
        return float(self.near_errors.min() if rule == "oracle" else self.near_errors[self.pick(rule)])

    def right(self, particle: int, threshold: float) -> bool:
        """Whether the particle's pose, or a turn of it about the shape's free axis, is within
        ``threshold`` diameters of the truth."""
        error = self.errors[particle]
        if self.family_errors is not None:
            error = min(error, self.family_errors[particle])
        return bool(error < threshold)

    def ranking_key(self, rule: str) -> np.ndarray:
        if self.failed:
            return np.full(len(self.errors), np.inf)
        if rule in SELECTION_RULES:
            key = rank_key(rule, self.score_key, self.latent, self.violation, self.verify_weight, self.residual)
            twins = {} if self.twin_of is None else {i: int(s) for i, s in enumerate(self.twin_of) if s >= 0}
            if twins and self.residual is not None:  # as the engine ranked its twins
                key = below_seeds(key, self.residual, self.violation, twins, TWIN_BETTER, TWIN_VIOLATION)
            return key
        return {"single": np.arange(len(self.errors)), "oracle": self.errors}[rule]


def failed_target(g, symmetric: bool, particles: int) -> TargetResult:
    """A target whose mask left no point to estimate from: every particle misses."""
    inf = np.full(particles, np.inf)
    return TargetResult(g.scene_id, g.im_id, g.obj_id, symmetric, inf, inf, inf,
                        np.tile(np.eye(3), (particles, 1, 1)), np.zeros((particles, 3)), 0.0)


def record_name(scene_id: int, im_id: int) -> str:
    return f"{scene_id:06d}_{im_id:06d}"


def save_records(path: Path, results: list[TargetResult]) -> None:
    """One image's results as an .npz of stacked arrays (no pickles), written whole or not at all.
    Absent optional fields are stored as NaN rows with a flag."""
    P = len(results[0].errors)
    nan = np.full(P, np.nan)
    arrays = {
        "ids": np.array([[r.scene_id, r.im_id, r.obj_id] for r in results], dtype=np.int64),
        "symmetric": np.array([r.symmetric for r in results]),
        "errors": np.stack([r.errors for r in results]),
        "score_key": np.stack([r.score_key for r in results]),
        "latent": np.stack([r.latent for r in results]),
        "R": np.stack([r.R for r in results]),
        "t": np.stack([r.t for r in results]),
        "seconds": np.array([r.seconds for r in results]),
        "verified": np.array([r.violation is not None for r in results]),
        "violation": np.stack([nan if r.violation is None else r.violation for r in results]),
        "verify_weight": np.array([r.verify_weight for r in results]),
        "shaped": np.array([r.shape_errors is not None for r in results]),
        "shape_errors": np.stack([nan if r.shape_errors is None else r.shape_errors for r in results]),
        "stages": np.array([json.dumps(r.stages) for r in results]),
        "has_residual": np.array([r.residual is not None for r in results]),
        "residual": np.stack([nan if r.residual is None else r.residual for r in results]),
        "second_look_dropped": np.array([r.second_look_dropped for r in results]),
        "has_family": np.array([r.family_errors is not None for r in results]),
        "family_errors": np.stack([nan if r.family_errors is None else r.family_errors for r in results]),
        "has_twins": np.array([r.twin_of is not None for r in results]),
        "twin_of": np.stack([np.full(P, -1) if r.twin_of is None else r.twin_of for r in results]),
        "has_near": np.array([r.near_errors is not None for r in results]),
        "near_errors": np.stack([nan if r.near_errors is None else r.near_errors for r in results]),
    }
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def load_records(path: Path) -> list[TargetResult]:
    """The results :func:`save_records` wrote."""
    with np.load(path, allow_pickle=False) as a:
        a = {k: a[k] for k in a.files}
    return [
        TargetResult(int(ids[0]), int(ids[1]), int(ids[2]), bool(a["symmetric"][i]), a["errors"][i],
                     a["score_key"][i], a["latent"][i], a["R"][i], a["t"][i], float(a["seconds"][i]),
                     a["violation"][i] if a["verified"][i] else None, float(a["verify_weight"][i]),
                     json.loads(str(a["stages"][i])), a["shape_errors"][i] if a["shaped"][i] else None,
                     a["residual"][i] if "residual" in a and a["has_residual"][i] else None,
                     float(a["second_look_dropped"][i]) if "second_look_dropped" in a else 0.0,
                     a["family_errors"][i] if "has_family" in a and a["has_family"][i] else None,
                     a["near_errors"][i] if "has_near" in a and a["has_near"][i] else None,
                     a["twin_of"][i] if "has_twins" in a and a["has_twins"][i] else None)
        for i, ids in enumerate(a["ids"])
    ]


def write_csv(path: Path, results: list[TargetResult], rule: str) -> None:
    """BOP results CSV. ``score`` is higher-is-better: 1 / (1 + key) of the rule's ranking key."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scene_id", "im_id", "obj_id", "score", "R", "t", "time"])
        for r in results:
            i = r.pick(rule)
            key = 0.0
            if rule in SELECTION_RULES:
                key = r.ranking_key(rule)[i] * (MM if rule == "latent" else 1.0)
            w.writerow(csv_row(r, i, float(key)))


def csv_row(r: TargetResult, i: int, key: float, turn: np.ndarray | None = None) -> list:
    """The BOP results row of particle ``i`` of a target, scored 1 / (1 + ``key``); its pose with
    the object turned by ``turn (4, 4)`` (object frame, metres) first where given."""
    R, t = r.R[i], r.t[i]
    if turn is not None:
        R, t = R @ turn[:3, :3], R @ turn[:3, 3] + t
    return [r.scene_id, r.im_id, r.obj_id, f"{1.0 / (1.0 + key):.6g}", " ".join(f"{v:.8f}" for v in R.reshape(-1)),
            " ".join(f"{v:.4f}" for v in t * MM), f"{r.seconds:.4f}"]


def read_csv(path: Path) -> list[dict]:
    """Rows of a BOP results CSV, with R as (3, 3) and t as (3,) in mm."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [
        {"scene_id": int(r["scene_id"]), "im_id": int(r["im_id"]), "obj_id": int(r["obj_id"]),
         "score": float(r["score"]), "R": np.array(r["R"].split(), dtype=float).reshape(3, 3),
         "t": np.array(r["t"].split(), dtype=float), "time": float(r["time"])}
        for r in rows
    ]
