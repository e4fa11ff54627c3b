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
        keep &= _facing(normals, intrinsics, noise.grazing_cos)
    if noise.random_dropout > 0:
        keep &= rng.random(depth_m.shape) >= noise.random_dropout
    return np.where(keep, noisy, 0.0).astype(np.float32)


def _facing(normals: np.ndarray, intrinsics: CameraIntrinsics, min_cos: float) -> np.ndarray:
    """(H, W) bool: pixels whose surface meets the ray at |cos incidence| >= min_cos (not grazing)."""
    rays = intrinsics.pixel_rays()
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return np.abs(np.einsum("hwc,hwc->hw", rays, normals)) >= min_cos


def _near_depth_edge(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: valid pixels with a 4-neighbour that is missing or differs by > jump_m."""
    padded = np.pad(depth_m, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    edge = np.zeros(depth_m.shape, dtype=bool)
    for neighbour in (padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]):
        edge |= (neighbour <= 0) | (np.abs(neighbour - centre) > jump_m)
    return edge & (depth_m > 0)


# ------------------------------------------------------------------ other sensor families
# The structured-light model above is what the project's first datasets used. Training on one
# sensor lets the network learn its artefacts; the families below, drawn per image by
# ``random_sensor``, make the artefacts a nuisance instead of a cue.

SENSOR_KINDS = ("structured_light", "stereo", "tof")


@dataclass(frozen=True)
class StructuredLight:
    """Kinect v1 / Xtion: ``noise`` (axial noise, disparity steps, dropouts) plus the projector's
    shadow (background pixels beside a foreground edge that the projector cannot light) and
    blob-shaped holes where the surface is dark."""

    noise: SensorNoise = SensorNoise()
    shadow: bool = True
    hole_fraction: float = 0.01
    hole_scale_px: float = 3.0


@dataclass(frozen=True)
class ActiveStereo:
    """RealSense D4xx: sub-pixel disparity error as spatially correlated speckle,
    sigma(z) = subpixel z^2 / (fx baseline); blob holes; foreground fattened over its edges by
    ``fatten_px``; flying pixels between foreground and background."""

    subpixel: float = 0.08
    baseline_m: float = 0.05
    speckle_px: float = 1.5
    hole_fraction: float = 0.02
    hole_scale_px: float = 4.0
    fatten_px: int = 2
    flying: float = 0.3
    edge_jump_m: float = 0.02
    min_range_m: float = 0.2
    max_range_m: float = 4.0


@dataclass(frozen=True)
class TimeOfFlight:
    """Azure Kinect / Kinect v2: sigma(z) = base + relative z; multipath, which pushes depth
    farther near concave corners (bias ``multipath`` times the depth's excess over its local
    blur, clipped to ``multipath_max_m``); many flying pixels; dropout at grazing incidence."""

    sigma_base_m: float = 0.0015
    sigma_relative: float = 0.0015
    multipath: float = 0.5
    multipath_scale_px: float = 8.0
    multipath_max_m: float = 0.015
    flying: float = 0.6
    edge_jump_m: float = 0.02
    grazing_cos: float = 0.1
    random_dropout: float = 0.002
    min_range_m: float = 0.25
    max_range_m: float = 5.0


Sensor = StructuredLight | ActiveStereo | TimeOfFlight


def random_sensor(kinds: tuple[str, ...], rng: np.random.Generator) -> Sensor:
    """A sensor family drawn from ``kinds`` (names in SENSOR_KINDS), at a noise level drawn
    within the family: ×0.5–2 on its noise, and its artefacts' strengths drawn around the defaults."""
    unknown = [k for k in kinds if k not in SENSOR_KINDS]
    if not kinds or unknown:
        raise ValueError(f"sensor kinds must be a non-empty subset of {SENSOR_KINDS}, got {kinds}")
    kind = kinds[int(rng.integers(len(kinds)))]
    level = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    if kind == "structured_light":
        base = SensorNoise()
        return StructuredLight(
            noise=SensorNoise(sigma_base_m=base.sigma_base_m * level,
                              sigma_quadratic_per_m=base.sigma_quadratic_per_m * level,
                              edge_dropout=float(rng.uniform(0.2, 0.8)), grazing_cos=float(rng.uniform(0.05, 0.25)),
                              random_dropout=float(rng.uniform(0.0, 0.01)), min_range_m=0.3),
            shadow=bool(rng.random() < 0.8), hole_fraction=float(rng.uniform(0.0, 0.04)),
        )
    if kind == "stereo":
        return ActiveStereo(subpixel=0.08 * level, hole_fraction=float(rng.uniform(0.0, 0.06)),
                            fatten_px=int(rng.integers(0, 4)), flying=float(rng.uniform(0.0, 0.6)))
    return TimeOfFlight(sigma_base_m=0.0015 * level, sigma_relative=0.0015 * level,
                        multipath=float(rng.uniform(0.2, 1.0)), flying=float(rng.uniform(0.3, 0.9)))


def apply_sensor(depth_m: np.ndarray, normals: np.ndarray | None, intrinsics: CameraIntrinsics, sensor: Sensor,
                 rng: np.random.Generator) -> np.ndarray:
    """Noisy (H, W) float32 depth in metres (0 = missing) from clean depth (H, W) m, by ``sensor``'s family."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if isinstance(sensor, SensorNoise):
        return apply_sensor_noise(depth_m, normals, intrinsics, sensor, rng)
    if isinstance(sensor, StructuredLight):
        out = apply_sensor_noise(depth_m, normals, intrinsics, sensor.noise, rng).astype(np.float64)
        if sensor.shadow:
            out[projector_shadow(depth_m, intrinsics.fx * sensor.noise.baseline_m)] = 0.0
        out[blob_holes(depth_m.shape, sensor.hole_fraction, sensor.hole_scale_px, rng)] = 0.0
        return out.astype(np.float32)
    if isinstance(sensor, ActiveStereo):
        return _stereo(depth_m, intrinsics, sensor, rng)
    if isinstance(sensor, TimeOfFlight):
        return _tof(depth_m, normals, intrinsics, sensor, rng)
    raise TypeError(f"unknown sensor model {type(sensor).__name__}")


def projector_shadow(depth_m: np.ndarray, focal_baseline: float, max_shift: int = 48) -> np.ndarray:
    """(H, W) bool: pixels the projector, ``baseline`` to the camera's right, cannot light.

    A pixel at disparity d is shadowed when a pixel s columns to its right has a disparity
    larger by at least s: the nearer surface there blocks the projector's ray."""
    valid = depth_m > 0
    disparity = np.where(valid, focal_baseline / np.maximum(depth_m, 1e-6), 0.0)
    shadow = np.zeros(depth_m.shape, dtype=bool)
    for s in range(1, min(max_shift, depth_m.shape[1] - 1) + 1):
        blocker = disparity[:, s:] - disparity[:, :-s] >= s
        shadow[:, :-s] |= blocker & valid[:, s:]
    return shadow & valid


def blob_holes(shape: tuple[int, int], fraction: float, scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) bool: about ``fraction`` of the image in blobs of about ``scale_px`` pixels."""
    if fraction <= 0:
        return np.zeros(shape, dtype=bool)
    field = smooth_noise(shape, scale_px, rng)
    return field > np.quantile(field, 1.0 - fraction)


def smooth_noise(shape: tuple[int, int], scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) Gaussian noise low-passed at ``scale_px``, rescaled to unit std."""
    from scipy.ndimage import gaussian_filter

    field = gaussian_filter(rng.standard_normal(shape), scale_px) if scale_px > 0 else rng.standard_normal(shape)
    return field / max(float(field.std()), 1e-12)


def _edge_bands(depth_m: np.ndarray, jump_m: float, width: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Near and far depth over a (2 width + 1)² window, and the band where they differ by > jump_m."""
    from scipy.ndimage import maximum_filter, minimum_filter

    size = 2 * width + 1
    near = minimum_filter(np.where(depth_m > 0, depth_m, np.inf), size=size)
    near = np.where(np.isfinite(near), near, depth_m)  # no valid neighbour: no edge
    far = maximum_filter(depth_m, size=size)
    band = (depth_m > 0) & (far - near > jump_m)
    return near, far, band


def _flying_pixels(depth_m: np.ndarray, jump_m: float, probability: float, rng: np.random.Generator) -> np.ndarray:
    """Depth with a ``probability`` of each edge pixel lying between the surfaces either side."""
    if probability <= 0:
        return depth_m
    near, far, band = _edge_bands(depth_m, jump_m)
    fly = band & (rng.random(depth_m.shape) < probability)
    mix = rng.uniform(0.1, 0.9, depth_m.shape)
    return np.where(fly, near + mix * (far - near), depth_m)


def _in_range(depth_m: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.where((depth_m >= lo) & (depth_m <= hi), depth_m, 0.0).astype(np.float32)


def _stereo(depth_m: np.ndarray, intrinsics: CameraIntrinsics, s: ActiveStereo, rng: np.random.Generator) -> np.ndarray:
    valid = depth_m > 0
    out = depth_m.copy()
    if s.fatten_px > 0:
        near, _, band = _edge_bands(depth_m, s.edge_jump_m, s.fatten_px)
        out = np.where(band, near, out)  # the matcher's window drags the nearer surface over the edge
    out = _flying_pixels(out, s.edge_jump_m, s.flying, rng)
    sigma = s.subpixel * out ** 2 / (intrinsics.fx * s.baseline_m)
    speckle = 0.7 * smooth_noise(depth_m.shape, s.speckle_px, rng) + 0.3 * rng.standard_normal(depth_m.shape)
    out = out + sigma * speckle
    out[blob_holes(depth_m.shape, s.hole_fraction, s.hole_scale_px, rng)] = 0.0
    return _in_range(np.where(valid, out, 0.0), s.min_range_m, s.max_range_m)


def _tof(depth_m: np.ndarray, normals: np.ndarray | None, intrinsics: CameraIntrinsics, s: TimeOfFlight,
         rng: np.random.Generator) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    valid = depth_m > 0
    weight = gaussian_filter(valid.astype(np.float64), s.multipath_scale_px)
    local = gaussian_filter(depth_m, s.multipath_scale_px) / np.maximum(weight, 1e-6)
    # Concave: the pixel lies behind its neighbourhood; light bounced off the nearer walls arrives late.
    bias = np.clip(s.multipath * (depth_m - local), 0.0, s.multipath_max_m)
    out = np.where(valid, depth_m + bias, 0.0)
    out = _flying_pixels(out, s.edge_jump_m, s.flying, rng)
    out = out + rng.standard_normal(depth_m.shape) * (s.sigma_base_m + s.sigma_relative * out)
    keep = valid & (rng.random(depth_m.shape) >= s.random_dropout)
    if s.grazing_cos > 0 and normals is not None:
        keep &= _facing(normals, intrinsics, s.grazing_cos)
    return _in_range(np.where(keep, out, 0.0), s.min_range_m, s.max_range_m)
