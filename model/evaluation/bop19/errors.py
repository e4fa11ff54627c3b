"""BOP19's three pose errors: MSSD and MSPD, minimised over an object's symmetries, and VSD over
distance images, with the projections and visibility masks they take. Lengths in mm.

Example:
    >>> pts = np.array([[50.0, 0, 0], [-50.0, 0, 0], [0, 20.0, 0]])
    >>> I, t = np.eye(3), np.array([0, 0, 500.0])
    >>> mssd(I, t + [10.0, 0, 0], I, t, pts, np.eye(4)[None])  # a pure shift moves every vertex alike
    10.0
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

VSD_DELTA = 15.0  # mm: the visibility tolerance of BOP19 (5 for ITODD, which this project does not use)
VSD_TAUS = np.arange(1, 11) * 0.05  # misalignment tolerances, × diameter
MSPD_WIDTH = 640.0  # px: MSPD is measured as if in an image this wide
# Symmetries per block of the MSSD/MSPD search: (block, vertices, 3) float64 stays ~20 MB.
_SYMMETRY_BLOCK = 96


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
