"""Camera intrinsics, depth back-projection and fixed-size point sampling."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera in pixels: pixel (col u, row v) has its centre at (u, v).

    Projection of a camera-frame point (x, y, z): u = fx x / z + cx, v = fy y / z + cy.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 calibration matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def linemod(cls) -> CameraIntrinsics:
        """The Linemod Kinect camera, 640x480 (BOP ``lm``)."""
        return cls(fx=572.4114, fy=573.57043, cx=325.2611, cy=242.04899, width=640, height=480)

    @classmethod
    def from_K(cls, K: np.ndarray | list[float], width: int, height: int) -> CameraIntrinsics:
        """From a 3x3 matrix or BOP's 9 row-major numbers; skew must be zero."""
        k = np.asarray(K, dtype=np.float64).reshape(-1)
        if k.size != 9:
            raise ValueError(f"cam_K must have 9 entries, got {k.size}")
        if k[1] != 0.0 or k[3] != 0.0 or k[6] != 0.0 or k[7] != 0.0 or k[8] != 1.0:
            raise ValueError(f"cam_K must be [[fx,0,cx],[0,fy,cy],[0,0,1]], got {k.tolist()}")
        return cls(fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
                   width=int(width), height=int(height))

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) ray directions with z = 1 through every pixel centre (float64)."""
        u = (np.arange(self.width) - self.cx) / self.fx
        v = (np.arange(self.height) - self.cy) / self.fy
        rays = np.empty((self.height, self.width, 3))
        rays[..., 0] = u[None, :]
        rays[..., 1] = v[:, None]
        rays[..., 2] = 1.0
        return rays


def backproject(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Camera-frame points (P, 3) in metres of the masked pixels with valid depth (> 0).

    depth_m: (H, W) Z-depth in metres (0 = no measurement); mask: (H, W) bool.
    Uses fx for x and fy for y (the paper's reference code used fx twice).
    """
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask)
    expected = (intrinsics.height, intrinsics.width)
    if depth_m.shape != expected:
        raise ValueError(f"depth shape {depth_m.shape} does not match intrinsics (H, W) {expected}")
    if mask.shape != expected:
        raise ValueError(f"mask shape {mask.shape} does not match intrinsics (H, W) {expected}")
    if mask.dtype != np.bool_:
        raise ValueError(f"mask must be bool, got {mask.dtype}")
    rows, cols = np.nonzero(mask & (depth_m > 0))
    z = depth_m[rows, cols].astype(np.float64)
    x = (cols - intrinsics.cx) * z / intrinsics.fx
    y = (rows - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1)


def sample_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly n rows of points (P, 3) -> (n, 3).

    Without replacement when P >= n; when P < n all points are kept and the rest are random
    repeats, so that every input point appears at least once.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {points.shape}")
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    count = points.shape[0]
    if count == 0:
        raise ValueError("cannot sample from zero points (empty mask or no valid depth)")
    if count >= n:
        return points[rng.choice(count, size=n, replace=False)]
    extra = rng.integers(0, count, size=n - count)
    return points[np.concatenate([rng.permutation(count), extra])]
