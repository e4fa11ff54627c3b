"""Camera-frame points of a depth window and the vector arithmetic the rules take them through,
each a coordinate at a time in the rounding numpy's own reductions have."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from model.data.pointcloud import CameraIntrinsics


def axis_rays(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """K's pixel rays (z = 1) as the x of each column's (W,) and the y of each row's (H,)."""
    return replace(K, height=1).pixel_rays()[0, :, 0], replace(K, width=1).pixel_rays()[:, 0, 1]


def point_map(depth_m: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(H, W, 3) C-contiguous camera-frame points of ``depth_m`` (H, W): the pixel rays, x (W,)
    by column and y (H,) by row, times the depth."""
    points = np.empty(depth_m.shape + (3,))
    np.multiply(x, depth_m, out=points[..., 0])
    np.multiply(y[:, None], depth_m, out=points[..., 1])
    points[..., 2] = depth_m  # the ray's z, 1, times the depth
    return points


def minus(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``points`` (..., 3) − ``origin`` (3,), C-contiguous, a coordinate at a time: numpy broadcasts
    a 3-vector over rows at several times the cost."""
    out = np.empty(points.shape)
    for j in range(3):
        np.subtract(points[..., j], origin[j], out=out[..., j])
    return out


def lengths(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The lengths of vectors of coordinates ``x, y, z`` (...) as np.linalg.norm(axis=-1) takes
    them from the vectors (its sum over the last axis adds in this order), without its reduction
    over three entries at a time."""
    return np.sqrt((x * x + y * y) + z * z)


def cross(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """The coordinates of a × b from those of a and b (each (N,)), by np.cross's arithmetic."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def rows_dot(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(K,): ``v`` (K, 3) @ ``n`` (3,), each row as numpy's matrix-vector product computes it over
    an image's rows (BLAS gemv); of a single row it would take a plain dot product, which rounds
    otherwise."""
    if len(v) == 1:
        return (np.repeat(v, 2, axis=0) @ n)[:1]
    return v @ n
