"""Pose error metrics as the paper and BOP define them (docs/evaluation.md).

ADD is the mean distance between model points under the estimated and the true pose; ADD-S,
for symmetric objects, the mean distance from each truly-posed point to the nearest
estimated-posed one. A pose is correct at threshold τ when error < τ · diameter. AUC is the
mean recall over τ = 0, 0.005, …, 0.215 (44 values), as the paper's code computes it.

Example:
    >>> pts = np.array([[0.1, 0, 0], [-0.1, 0, 0]])
    >>> add(np.eye(3), np.array([0, 0, 0.01]), np.eye(3), np.zeros(3), pts)
    0.01
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import kendalltau, spearmanr

ACC_THRESHOLD = 0.1
AUC_THRESHOLDS = np.arange(0.0, 0.22, 0.005)  # 44 values; index 20 is exactly 0.1
# ADD over at most this many mesh vertices (evenly subsampled): the error is a mean, so a few
# thousand points pin it to well under 0.1 % while keeping ADD-S's nearest-neighbour search cheap.
MAX_METRIC_POINTS = 4000


def add(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray) -> float:
    """Mean ‖(R_e p + t_e) − (R_g p + t_g)‖ over ``points (M, 3)``."""
    est = points @ R_e.T + t_e
    gt = points @ R_g.T + t_g
    return float(np.linalg.norm(est - gt, axis=1).mean())


def adds(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray) -> float:
    """Mean over truly-posed points of the distance to the nearest estimated-posed point."""
    est = points @ R_e.T + t_e
    gt = points @ R_g.T + t_g
    distances, _ = cKDTree(est).query(gt, k=1)
    return float(distances.mean())


def pose_error(R_e, t_e, R_g, t_g, points: np.ndarray, symmetric: bool) -> float:
    """ADD-S for symmetric objects, ADD otherwise (same unit as ``points``)."""
    return (adds if symmetric else add)(R_e, t_e, R_g, t_g, points)


def recall(relative_errors: np.ndarray, threshold: float) -> float:
    """Fraction of errors (in diameters) strictly below ``threshold``."""
    e = np.asarray(relative_errors, dtype=float)
    return float((e < threshold).mean()) if e.size else float("nan")


def auc(relative_errors: np.ndarray) -> float:
    """Mean recall over :data:`AUC_THRESHOLDS`."""
    return float(np.mean([recall(relative_errors, th) for th in AUC_THRESHOLDS]))


def recall_curve(relative_errors: np.ndarray) -> np.ndarray:
    """Recall at every threshold in :data:`AUC_THRESHOLDS`. ``-> (44,)``."""
    return np.array([recall(relative_errors, th) for th in AUC_THRESHOLDS])


def rank_correlation(rule_keys: np.ndarray, errors: np.ndarray) -> tuple[float, float]:
    """Spearman and Kendall correlation between a rule's ranking key (small = better) and the
    particles' true errors; 1.0 means the rule orders particles exactly by error. Constant
    inputs have no ranking and give NaN."""
    if np.ptp(rule_keys) == 0 or np.ptp(errors) == 0:
        return float("nan"), float("nan")
    return float(spearmanr(rule_keys, errors).statistic), float(kendalltau(rule_keys, errors).statistic)


def metric_points(vertices: np.ndarray) -> np.ndarray:
    """The vertices ``(V, 3)`` ADD(-S) is measured over: every k-th, k = V // :data:`MAX_METRIC_POINTS`
    (at least 1). ``-> (M, 3)``."""
    step = max(1, len(vertices) // MAX_METRIC_POINTS)
    return vertices[::step]
