"""A structured-light depth-sensor model (Kinect v1, the Linemod camera), applied to clean depth.

Effects, in the order applied:
1. axial Gaussian noise whose std grows with depth, sigma(z) = a + b (z - z0)^2
   (defaults: the Kinect v1 fit of Nguyen, Izadi and Lovell, 3DIMPVT 2012);
2. quantisation in disparity, as the sensor measures disparity in 1/8 px steps, so the depth
   step grows with z^2 (about 3 mm at 1 m with a 7.5 cm baseline);
3. missing pixels: beside depth discontinuities (the projector and camera see different
   sides of an edge), at grazing incidence, at random, and outside the working range.
Lateral (x, y) noise is not modelled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.pointcloud import CameraIntrinsics


@dataclass(frozen=True)
class SensorNoise:
    """Parameters of ``apply_sensor_noise``; every effect is off when its parameter is 0."""

    sigma_base_m: float = 0.0012
    sigma_quadratic_per_m: float = 0.0019
    sigma_reference_m: float = 0.4
    baseline_m: float = 0.075
    disparity_steps_per_px: int = 8
    edge_jump_m: float = 0.02
    edge_dropout: float = 0.5
    grazing_cos: float = 0.15
    random_dropout: float = 0.002
    min_range_m: float = 0.4
    max_range_m: float = 4.0

    def __post_init__(self) -> None:
        for name in ("sigma_base_m", "sigma_quadratic_per_m", "baseline_m", "edge_jump_m", "min_range_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("edge_dropout", "random_dropout", "grazing_cos"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.disparity_steps_per_px < 0:
            raise ValueError(f"disparity_steps_per_px must be >= 0, got {self.disparity_steps_per_px}")
        if not self.max_range_m > self.min_range_m:
            raise ValueError(f"max_range_m ({self.max_range_m}) must exceed min_range_m ({self.min_range_m})")

    def sigma(self, depth_m: np.ndarray) -> np.ndarray:
        """Axial noise std (m) at Z-depth depth_m (m)."""
        return self.sigma_base_m + self.sigma_quadratic_per_m * (depth_m - self.sigma_reference_m) ** 2


def apply_sensor_noise(
    depth_m: np.ndarray,
    normals: np.ndarray | None,
    intrinsics: CameraIntrinsics,
    noise: SensorNoise,
    rng: np.random.Generator,
) -> np.ndarray:
    """Noisy (H, W) float32 depth in metres (0 = missing) from clean depth (H, W) m.

    normals: (H, W, 3) unit camera-frame surface normals (as ``Rendering.normal``) for the
    grazing-angle dropout, or None to skip it.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    expected = (intrinsics.height, intrinsics.width)
    if depth_m.shape != expected:
        raise ValueError(f"depth shape {depth_m.shape} does not match intrinsics (H, W) {expected}")
    if normals is not None and normals.shape != expected + (3,):
        raise ValueError(f"normals must have shape {expected + (3,)}, got {normals.shape}")
    valid = depth_m > 0
    noisy = depth_m + rng.standard_normal(depth_m.shape) * noise.sigma(depth_m)

    if noise.disparity_steps_per_px > 0 and noise.baseline_m > 0:
        focal_baseline = intrinsics.fx * noise.baseline_m  # disparity (px) = f b / z
        with np.errstate(divide="ignore"):
            disparity = np.where(valid, focal_baseline / np.maximum(noisy, 1e-6), 0.0)
        steps = np.round(disparity * noise.disparity_steps_per_px)
        with np.errstate(divide="ignore"):
            noisy = np.where(steps > 0, focal_baseline * noise.disparity_steps_per_px / steps, 0.0)

    keep = valid & (noisy >= noise.min_range_m) & (noisy <= noise.max_range_m)
    if noise.edge_dropout > 0:
        keep &= ~(_near_depth_edge(depth_m, noise.edge_jump_m) & (rng.random(depth_m.shape) < noise.edge_dropout))
    if noise.grazing_cos > 0 and normals is not None:
        rays = intrinsics.pixel_rays()
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        cos_incidence = np.abs(np.einsum("hwc,hwc->hw", rays, normals))
        keep &= cos_incidence >= noise.grazing_cos
    if noise.random_dropout > 0:
        keep &= rng.random(depth_m.shape) >= noise.random_dropout
    return np.where(keep, noisy, 0.0).astype(np.float32)


def _near_depth_edge(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: valid pixels with a 4-neighbour that is missing or differs by > jump_m."""
    padded = np.pad(depth_m, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    edge = np.zeros(depth_m.shape, dtype=bool)
    for neighbour in (padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]):
        edge |= (neighbour <= 0) | (np.abs(neighbour - centre) > jump_m)
    return edge & (depth_m > 0)
