"""The support plane around a mask (the ``plane`` rule): RANSAC over a ring of pixels just outside
it, the test of a pixel against it by distance and local normal, and the parts of the mask on it
that go on beyond the mask."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import label

from model.inference.clean.config import CleanConfig
from model.inference.clean.geometry import cross, lengths, minus, point_map, rows_dot
from model.inference.clean.windows import grow


@dataclass(frozen=True)
class Plane:
    """The support plane: unit normal ``normal`` (3,) through ``centroid`` (3,); ``points``
    (h, w, 3) C-contiguous, the window's points over the part of it the rules ask about and the
    ``span`` pixels around it that its normals look at, the first at window pixel ``origin``."""

    normal: np.ndarray
    centroid: np.ndarray
    points: np.ndarray
    origin: tuple[int, int]
    config: CleanConfig
    span: int

    def holds(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(K,) bool: whether the window pixels (``rows``, ``cols`` (K,)) have depth, lie within
        tolerance of the plane and face as it does (:func:`surface_normals`). Each pixel's answer is the
        one it has over the whole window, asked wherever the rules need it."""
        at = (rows - self.origin[0]) * self.points.shape[1] + (cols - self.origin[1])
        points = np.take(self.points.reshape(-1, 3), at, axis=0)
        z = points[:, 2]
        tolerance = self.config.plane_tolerance_m * (1.0 + z ** 2)
        near = (z > 0) & (np.abs(rows_dot(minus(points, self.centroid), self.normal)) < tolerance)
        on = np.flatnonzero(near)
        normals = surface_normals(self.points, np.take(at, on), self.span)
        near[on] = np.abs(rows_dot(normals, self.normal)) >= self.config.plane_normal_cos
        return near


def support_plane(depth_m: np.ndarray, mask: np.ndarray, rays: tuple[np.ndarray, np.ndarray],
                  box: tuple[slice, slice], config: CleanConfig, span: int = 4) -> Plane | None:
    """The dominant plane of the ring around the mask, ``depth_m``, ``mask`` (H, W), at least
    ``plane_min_inliers`` of it, found by RANSAC; None if the ring has no such plane.
    ``rays``: :func:`axis_rays`; ``box``: the part of the window the rules ask about."""
    x, y = rays
    inner, outer = config.plane_ring_px
    ring = np.flatnonzero(grow(mask, outer) & ~grow(mask, inner) & (depth_m > 0))
    if len(ring) < 30:
        return None
    rng = np.random.default_rng(config.seed)
    if len(ring) > 2000:
        ring = np.take(ring, rng.choice(len(ring), 2000, replace=False))
    rows, cols = np.divmod(ring, mask.shape[1])
    z = np.take(depth_m, ring)
    ring_points = np.stack([x[cols] * z, y[rows] * z, z], axis=1)
    tolerance = config.plane_tolerance_m * (1.0 + z ** 2)
    best = ransac(ring_points, tolerance, rng, config.plane_iterations)
    if best is None:
        return None
    # Refit to the inliers so the tolerance is measured from the least-squares plane.
    n, p0 = best
    inl = np.compress(np.abs((ring_points - p0) @ n) < tolerance, ring_points, axis=0)
    centroid = inl.mean(axis=0)
    n = np.linalg.svd(inl - centroid, full_matrices=False)[2][-1]
    if (np.abs((ring_points - centroid) @ n) < tolerance).sum() < config.plane_min_inliers * len(ring_points):
        return None
    reach = tuple(slice(max(part.start - span, 0), min(part.stop + span, size))
                  for part, size in zip(box, mask.shape))
    points = point_map(depth_m[reach], x[reach[1]], y[reach[0]])
    return Plane(n, centroid, points, (reach[0].start, reach[1].start), config, span)


def ransac(points: np.ndarray, tolerance: np.ndarray, rng: np.random.Generator,
           iterations: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The unit normal (3,) and a point (3,) of the plane through the first of ``iterations``
    random triples of ``points`` (N, 3) that has the most of them within ``tolerance`` (N,) of it;
    None when no plane has any. The triples are drawn one after another, as a loop over them would."""
    triples = np.array([rng.choice(len(points), 3, replace=False) for _ in range(iterations)])
    p = points[triples]  # (I, 3, 3)
    n = np.stack(cross((p[:, 1] - p[:, 0]).T, (p[:, 2] - p[:, 0]).T), axis=-1)
    # Each length as np.linalg.norm takes a vector's: the square root of its dot product.
    norm = np.sqrt((n[:, None, :] @ n[:, :, None])[:, 0, 0])
    usable = ~(norm < 1e-12)  # three points on a line span no plane
    if not usable.any():
        return None
    n, p0 = n[usable] / norm[usable, None], p[usable, 0]
    inliers = _count_within(points, tolerance, n, p0)
    best = int(np.argmax(inliers))  # the first of the best, as a loop keeping only a strictly better one
    if inliers[best] == 0:
        return None
    return n[best], p0[best]


def _count_within(points: np.ndarray, tolerance: np.ndarray, normals: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """(I,) int: how many of ``points`` (N, 3) lie within ``tolerance`` (N,) of each plane (unit
    normal ``normals`` (I, 3) through ``origins`` (I, 3)), as ``np.abs((points - origin) @ normal)
    < tolerance`` counts them.

    One matrix product gives every distance in tolerances, (points, 1) / tolerance against
    (normal, -origin · normal), to within a few ulps of the terms' sizes of that expression's; a
    plane with a point within a far wider margin of its tolerance is counted by the expression."""
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero tolerance counts none either way
        scaled = np.empty((len(points), 4))
        np.divide(points, tolerance[:, None], out=scaled[:, :3])
        np.divide(1.0, tolerance, out=scaled[:, 3])
        planes = np.empty((len(normals), 4))
        planes[:, :3] = normals
        planes[:, 3] = -(origins * normals).sum(axis=1)
        distance = planes @ scaled.T  # (I, N)
        np.abs(distance, out=distance)
        margin = 1e-12 * (1.0 + (np.abs(points).sum(axis=1) + np.abs(origins).sum(axis=1).max() + 1.0) / tolerance)
        inliers = np.count_nonzero(distance < 1.0 - margin, axis=1)
        unsure = np.flatnonzero(inliers != np.count_nonzero(distance < 1.0 + margin, axis=1))
    for i in unsure.tolist():
        inliers[i] = (np.abs((points - origins[i]) @ normals[i]) < tolerance).sum()
    return inliers


def surface_normals(points: np.ndarray, at: np.ndarray, span: int) -> np.ndarray:
    """(K, 3) unit surface normals at the flat pixel indices ``at`` (K,), with depth, of the point
    map (H, W, 3) C-contiguous: along each image axis, the difference to the pixel ``span`` away
    on whichever side changes less in depth, so that a pixel beside a depth edge takes its own
    surface's normal, not a blend of both surfaces' (a table pixel beside an object's outline is
    still the table's). 0 where an axis has a pixel with depth on neither side within the map."""
    h, w = points.shape[:2]
    flat = points.reshape(-1, 3)
    rows, cols = np.divmod(at, w)
    # (2, K): along the rows, then the columns, the pixel ``span`` after and the one before.
    after_in = np.stack([cols + span < w, rows + span < h])
    before_in = np.stack([cols >= span, rows >= span])
    step = np.array([[span], [span * w]])
    # Off the map the pixel itself stands in, flagged off, so its point goes unused.
    after = np.take(flat, np.where(after_in, at + step, at), axis=0).transpose(0, 2, 1)  # (2, 3, K)
    before = np.take(flat, np.where(before_in, at - step, at), axis=0).transpose(0, 2, 1)
    here = np.take(flat, at, axis=0).T  # (3, K)
    after_ok, before_ok = after_in & (after[:, 2] > 0), before_in & (before[:, 2] > 0)
    after, before = after - here, here - before
    use_after = after_ok & (~before_ok | (np.abs(after[:, 2]) <= np.abs(before[:, 2])))
    tangents = np.where(use_after[:, None], after, np.where(before_ok[:, None], before, 0.0))
    n = cross(tangents[0], tangents[1])
    norm = lengths(*n)
    return np.stack([np.where(norm > 0, c / np.maximum(norm, 1e-12), 0.0) for c in n], axis=-1)


def going_on(plane: Plane, mask: np.ndarray, valid: np.ndarray, origin: tuple[int, int]) -> np.ndarray:
    """The pixels of ``valid`` (H, W) bool on ``plane`` in parts of it, 8-connected, that go on
    beyond ``mask`` (H, W) bool: the table a grown mask brought in continues out of it, where a
    mug's floor is walled in. ``origin``: the window pixel (row, column) of these arrays' first.

    A part goes on beyond the mask through a pixel beside it, so the parts are found within the
    mask and a pixel around it."""
    w = mask.shape[1]

    def holds(at: np.ndarray) -> np.ndarray:
        rows, cols = np.divmod(at, w)
        return plane.holds(rows + origin[0], cols + origin[1])

    on = np.zeros_like(mask)
    at = np.flatnonzero(valid | (grow(mask, 1) & ~mask))
    on.ravel()[at] = holds(at)
    if not (on & valid).any():
        return np.zeros_like(valid)
    parts = label(on, structure=np.ones((3, 3), dtype=bool))[0]
    out = np.unique(parts[on & ~mask])
    return valid & np.isin(parts, out[out > 0])
