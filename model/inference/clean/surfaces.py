"""The mask's smooth surfaces: 4-neighbours joined where their depths differ by less than a jump,
the band along depth edges left to join a surface afterwards, its flying pixels to none (the
``flying`` and ``discontinuity`` rules' segmentation)."""
from __future__ import annotations

import numpy as np
from scipy.ndimage import label

from model.inference.clean.config import CleanConfig
from model.inference.clean.windows import grow, window_extreme, window_values


def depth_jump(z: np.ndarray, config: CleanConfig) -> np.ndarray:
    return config.jump_m + config.jump_per_m2 * z ** 2


def same_surface(za: np.ndarray, zb: np.ndarray, config: CleanConfig) -> np.ndarray:
    """Whether neighbouring depths ``za, zb`` lie on one surface: no jump between them."""
    return np.abs(za - zb) <= depth_jump(np.minimum(za, zb), config)


def label_surfaces(depth_m: np.ndarray, keep: np.ndarray, config: CleanConfig) -> tuple[np.ndarray, int]:
    """(H, W) int surface labels (-1 off ``keep``, and on flying pixels) and the largest surface's
    label (-1 if none).

    With ``flying_px`` > 0, the pixels within ``flying_px`` of a depth edge among ``keep`` (the
    band where a sensor mixes the two surfaces' depths) join no surface at first: a chain of mixed
    depths across an edge would otherwise join an object to the background behind it anywhere
    along its outline. Each band pixel then joins the 4-neighbouring surface nearest in depth that
    it is smooth with, and one smooth with none is a flying pixel, labelled -1."""
    split = config.flying_px > 0
    band = _edge_band(depth_m, keep, config) if split else np.zeros_like(keep)
    if not (keep & ~band).any():
        split, band = False, np.zeros_like(keep)  # all edge: too small to split, segment it as it is
    labels = _components(depth_m, keep & ~band, config, smooth=split and bool(np.isfinite(depth_m).all()))
    labels = _join_band(depth_m, labels, band, config)
    sizes = np.bincount(np.compress((labels >= 0).ravel(), labels))
    return labels, int(np.argmax(sizes)) if len(sizes) else -1


def _edge_band(depth_m: np.ndarray, keep: np.ndarray, config: CleanConfig) -> np.ndarray:
    """(H, W) bool: the pixels of ``keep`` beside a depth edge, within ``flying_px``, and the lone
    outliers (more than a jump off the median depth of their window), which would otherwise mark
    an edge around every noisy pixel."""
    radius = config.flying_px
    z = np.where(keep, depth_m, np.nan)
    low, high = window_extreme(z, radius, np.nan, np.fmin, np.fmax)
    # A pixel whose window spans no jump is smooth with its window's median, which lies within the
    # span (the rounded arithmetic of same_surface and depth_jump is monotone): only the others need the median.
    with np.errstate(invalid="ignore"):
        unsure = keep & ~(high - low <= depth_jump(low, config))
    at = np.flatnonzero(unsure)
    # The median of each window's depths on ``keep``, as np.nanmedian takes it with NaN off it: the
    # mean of the middle two of its ``count`` values, sorted (NaN sorts last).
    values = np.sort(window_values(z, radius, at, np.nan), axis=1)
    count = window_values(keep, radius, at, False).sum(axis=1, keepdims=True)
    median = 0.5 * (np.take_along_axis(values, (count - 1) // 2, 1) + np.take_along_axis(values, count // 2, 1))
    outlier = np.zeros_like(keep)
    outlier.ravel()[at] = ~same_surface(np.take(depth_m, at), median[:, 0], config)
    if not outlier.any():
        return unsure
    # Only a window with an outlier in it loses a depth: elsewhere its extremes over the rest of
    # ``keep`` are those over ``keep``, and the band is where the window spans a jump.
    rest = keep & ~outlier
    redo = np.flatnonzero(grow(outlier, radius) & rest)
    depth, on = window_values(depth_m, radius, redo, 0.0), window_values(rest, radius, redo, False)
    near, far = np.where(on, depth, np.inf).min(axis=1), np.where(on, depth, -np.inf).max(axis=1)
    band = unsure.copy()
    band.ravel()[redo] = far - near > depth_jump(near, config)
    return band


def _components(depth_m: np.ndarray, keep: np.ndarray, config: CleanConfig, smooth: bool) -> np.ndarray:
    """(H, W) int labels of the smooth 4-connected surfaces of ``keep``, -1 off it, numbered in the
    order of their first pixels. ``smooth``: every 4-neighbour pair of ``keep`` is known to be
    smooth, as off an edge band, where no pixel's window spans a jump (the rounded arithmetic of
    same_surface and depth_jump is monotone, for finite depths).

    Otherwise labelled on a grid of twice the resolution where each pixel's right and lower
    neighbours sit between the two pixels, set where the two are smooth: its connected regions
    are the surfaces, and a region's first pixel in raster order is always a pixel's, never a join's."""
    if smooth:
        labels = label(keep, output=np.int64)[0]
        labels -= 1
        return labels
    h, w = keep.shape
    grid = np.zeros((2 * h - 1, 2 * w - 1), dtype=bool)
    grid[::2, ::2] = keep
    grid[::2, 1::2] = keep[:, :-1] & keep[:, 1:] & same_surface(depth_m[:, :-1], depth_m[:, 1:], config)
    grid[1::2, ::2] = keep[:-1] & keep[1:] & same_surface(depth_m[:-1], depth_m[1:], config)
    return label(grid, output=np.int64)[0][::2, ::2] - 1


def _join_band(depth_m: np.ndarray, labels: np.ndarray, band: np.ndarray, config: CleanConfig) -> np.ndarray:
    """``labels`` with each ``band`` pixel given the label of its 4-neighbour nearest in depth among
    those it is smooth with, growing from the labelled pixels a ring per pass (the band is
    2 flying_px + 1 wide at most); the rest stay -1."""
    h, w = labels.shape
    labels = labels.copy()
    flat, z = labels.ravel(), depth_m.ravel()
    at = np.flatnonzero(band)
    rows, cols = np.divmod(at, w)
    # (4, K): the neighbours up, down, left and right; off the image the pixel itself stands in,
    # never smooth with it.
    inside = np.stack([rows > 0, rows < h - 1, cols > 0, cols < w - 1])
    at_step = np.where(inside, at + np.array([-w, w, -1, 1])[:, None], at)
    own_z, step_z = np.take(z, at), np.take(z, at_step)
    smooth = inside & np.take((band | (labels >= 0)).ravel(), at_step) & same_surface(own_z, step_z, config)
    dz = np.abs(step_z - own_z)
    every = np.arange(len(at))
    own = np.take(flat, at)
    for _ in range(2 * config.flying_px + 1):
        open_ = own < 0
        if not open_.any():
            break
        step_labels = np.take(flat, at_step)
        joins = open_ & (step_labels >= 0) & smooth
        # The nearest in depth of the neighbours it joins, the first of them where two are as near.
        nearest = np.argmin(np.where(joins, dz, np.inf), axis=0)
        best = np.where(joins.any(axis=0), step_labels[nearest, every], own)
        if (best == own).all():
            break
        own = flat[at] = best
    return labels
