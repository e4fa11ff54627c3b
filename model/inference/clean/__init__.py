"""Clean a segmentation mask against its depth before the model sees the masked points.

A segmenter's mask is a hint, not the truth: a grown mask brings in the table, a wall or a
neighbour, and any mask brings in flying pixels and specks. ``clean_mask`` drops, in order:

1. ``plane``: points on the dominant plane of a ring of pixels just outside the mask (the support
   surface or wall the object stands against), found by RANSAC, whose local surface normal is
   the plane's too, in patches that go on beyond the mask: the object's sides where it meets the
   table are near the plane but face elsewhere, and a mug's floor is walled in, so both stay.
   A normal is taken on the pixel's own side of a depth edge, so the table right beside the
   object's outline is the table's. Skipped when the ring has no dominant plane (at least
   ``plane_min_inliers`` of it).
2. ``flying``: pixels within ``flying_px`` of a depth edge, where a sensor mixes the depths of
   the surfaces either side, and lone outliers, join the surfaces of rule 3 only where they are
   smooth with one; the rest are dropped. A chain of such mixed depths would otherwise join an
   object to the background behind it somewhere along its outline, and then no later rule could
   tell the two apart. ``flying_px = 0`` turns the rule off.
3. ``discontinuity``: the mask's pixels are split into surfaces, 4-neighbours joined where their
   depths differ by at most ``jump_m + jump_per_m2 z²``. The largest surface is the main one. A
   surface apart from it with background between the two is dropped: most pixels on the image
   line between them lie on the support plane or behind both, where an object cut in two by an
   occluder shows the occluder in front.
   A surface that touches the main one across a depth edge, or comes within ``attached_m`` of it
   in space, is attached and stays, here and in the ``small`` rule: a mug's handle, seen over the
   table through its hole. (Dropping every surface behind the main one across an edge removed under 1%
   more of a grown mask's background on real frames and, on a mug seen from above, half of it.)
4. ``rim``: surfaces that touch the main one across a depth edge, lie behind it where they touch
   and, by their median depth, more than ``rim_gap`` × the object's diameter behind its median,
   go on without a depth edge into what is known not to be the object (off the mask, or the
   support plane), and are thin (no pixel deeper inside the mask than ``rim_ratio`` of the main
   surface's own depth inside it): the background a grown mask sees just past the object's
   silhouette. A handle peeking out behind a mug's body stays, since the scene beyond it lies
   deeper still; so do a thick surface behind a rim and a sliver of a cup's inside seen past its
   rim, walled in by the cup. On every third target of the project's own test split, masks true
   and grown by 4 px, the object's own surfaces that the other tests let through lay 0.28-0.51
   diameters behind, and background from 0.01 (5% of it within 0.35): the gap test keeps all but
   68 of those 1,029 object pixels and drops 79% of that background.
5. ``small``: surfaces with fewer than ``min_component_fraction`` of the valid pixels (or fewer
   than ``min_component_points``) that are not attached: specks, flying pixels.
6. ``diameter``: points farther than ``diameter_margin`` × the object's diameter from the main
   surface's median point; no two points of the object are farther apart than its diameter.

What it cannot remove: background that continues the object's surface without a depth edge, off
the dominant plane. The model is trained on corrupted masks for that (``model.data.masks``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from math import sqrt

import numpy as np
from scipy.ndimage import distance_transform_cdt, distance_transform_edt, label

from model.data.pointcloud import CameraIntrinsics, backproject

RULES = ("plane", "flying", "discontinuity", "rim", "small", "diameter")


@dataclass(frozen=True)
class CleanConfig:
    jump_m: float = 0.01
    jump_per_m2: float = 0.01
    flying_px: int = 1
    plane_ring_px: tuple[int, int] = (3, 15)
    plane_tolerance_m: float = 0.005
    plane_min_inliers: float = 0.6
    plane_normal_cos: float = 0.8
    plane_iterations: int = 64
    min_component_fraction: float = 0.05
    min_component_points: int = 10
    attached_m: float = 0.015
    rim_ratio: float = 0.3
    rim_gap: float = 0.5
    diameter_margin: float = 1.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("jump_m", "jump_per_m2", "flying_px", "plane_tolerance_m", "min_component_fraction",
                     "diameter_margin", "rim_ratio", "rim_gap"):
            if getattr(self, name) < 0:
                raise ValueError(f"clean {name} must be ≥ 0, got {getattr(self, name)}")
        lo, hi = self.plane_ring_px
        if not 0 <= lo < hi:
            raise ValueError(f"clean plane_ring_px must satisfy 0 ≤ inner < outer, got {self.plane_ring_px}")


@dataclass
class CleanResult:
    """``mask (H, W)`` bool: the kept pixels (all with depth); ``valid``: masked pixels with depth;
    ``dropped``: pixels removed by each rule, in RULES order."""

    mask: np.ndarray
    valid: int
    dropped: dict[str, int] = field(default_factory=dict)

    @property
    def emptied_by(self) -> str | None:
        """The rule that removed the last pixels, when nothing is left (and something was there)."""
        if self.mask.any() or self.valid == 0:
            return None
        return next(r for r in reversed(RULES) if self.dropped.get(r, 0) > 0)


class EmptyAfterCleaning(ValueError):
    """Every valid masked pixel was dropped; ``rule`` is the one that dropped the last of them."""

    def __init__(self, result: CleanResult):
        self.rule = result.emptied_by
        super().__init__(f"all {result.valid} masked pixels with depth were dropped by the mask cleaning "
                         f"(the '{self.rule}' rule removed the last {result.dropped[self.rule]}); "
                         f"dropped per rule: {result.dropped}")


def clean_mask(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics, diameter_m: float,
               config: CleanConfig = CleanConfig()) -> CleanResult:
    """Apply the rules of this module to ``mask (H, W)`` bool over ``depth_m (H, W)`` metres (0: none)."""
    if not mask.any():
        return CleanResult(mask=np.zeros(mask.shape, dtype=bool), valid=0, dropped=dict.fromkeys(RULES, 0))
    # Every rule looks at most plane_ring_px[1] pixels beyond the mask: work on that window.
    rows, cols = _bbox_window(mask, config.plane_ring_px[1] + 1)
    camera = CameraIntrinsics(intrinsics.fx, intrinsics.fy, intrinsics.cx - cols.start, intrinsics.cy - rows.start,
                              cols.stop - cols.start, rows.stop - rows.start)
    result = _clean_window(np.asarray(depth_m)[rows, cols].astype(np.float64), mask[rows, cols], camera,
                           diameter_m, config)
    full = np.zeros(mask.shape, dtype=bool)
    full[rows, cols] = result.mask
    result.mask = full
    return result


def _bbox_window(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """bbox_window(mask, pad), from the rows and columns that hold a pixel: np.nonzero over a
    whole image costs more than cleaning a small object's window."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (slice(max(rows[0] - pad, 0), min(rows[-1] + pad + 1, mask.shape[0])),
            slice(max(cols[0] - pad, 0), min(cols[-1] + pad + 1, mask.shape[1])))


def observed_cloud(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics, diameter_m: float,
                   config: CleanConfig | None) -> np.ndarray:
    """The masked points (P, 3) m that the model sees: back-projected after ``clean_mask``, or
    straight when ``config`` is None; empty when nothing is left."""
    if config is not None:
        mask = clean_mask(depth_m, mask, intrinsics, diameter_m, config).mask
    return backproject(depth_m, mask, intrinsics)


def _clean_window(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics, diameter_m: float,
                  config: CleanConfig) -> CleanResult:
    rays = _rays(intrinsics)
    # Only the plane's ring reaches far beyond the mask; every other rule looks at most a pixel
    # beyond it, so they work on the mask's box grown by one.
    box = _bbox_window(mask, 1)
    origin = (box[0].start, box[1].start)
    plane = _support_plane(depth_m, mask, rays, box, config)
    window = mask.shape
    depth_m, mask = depth_m[box], mask[box]
    points = _points(depth_m, rays[0][box[1]], rays[1][box[0]])
    valid = mask & (depth_m > 0)
    result = CleanResult(mask=valid.copy(), valid=np.count_nonzero(valid))

    on_plane = _going_on(plane, mask, valid, origin) if plane is not None else np.zeros_like(valid)
    result.dropped["plane"] = np.count_nonzero(on_plane)
    result.mask &= ~on_plane

    labels, main = _surfaces(depth_m, result.mask, config)
    flying = result.mask & (labels < 0)
    result.dropped["flying"] = np.count_nonzero(flying)
    kept = result.mask & ~flying
    if main >= 0:
        # Surfaces touching the main one, or within ``attached_m`` of it in space, are the object's
        # own parts (a mug's handle) as often as not: they stay.
        # 4-neighbour pairs of a main-surface pixel and another surface's (across a depth edge)
        at_main, at_other = _neighbour_pairs(labels == main, (labels >= 0) & (labels != main))
        touching = set(np.unique(labels.ravel()[at_other]).tolist())
        main_at, others = _pixels_of(labels, main)
        attached = _close_to(points, main_at, others, config.attached_m, known=touching)
        apart = _beyond_background(depth_m, labels, main_at, others, plane, attached, origin, config)
        drop = (np.isin(labels, list(apart)) if apart else np.zeros_like(kept)) & kept
        result.dropped["discontinuity"] = np.count_nonzero(drop)
        kept &= ~drop
        known_background = (~mask | on_plane) & (depth_m > 0)
        rims = _rims(depth_m, labels, main_at, others, (at_main, at_other), mask, known_background, diameter_m,
                     config)
        rim = (np.isin(labels, list(rims)) if rims else np.zeros_like(kept)) & kept
        result.dropped["rim"] = np.count_nonzero(rim)
        kept &= ~rim
        sizes = np.bincount(np.compress(kept.ravel(), labels), minlength=labels.max() + 1)
        small = max(config.min_component_points, config.min_component_fraction * result.valid)
        is_small = sizes < small
        is_small[list(attached)] = False
        tiny = kept & is_small[labels]  # kept pixels are all on a surface: no label -1
        result.dropped["small"] = np.count_nonzero(tiny)
        kept &= ~tiny
        if np.take(kept, main_at).any():
            far = _far(points, main_at, kept, config.diameter_margin * diameter_m)
            result.dropped["diameter"] = np.count_nonzero(far)
            kept &= ~far
    for rule in RULES:
        result.dropped.setdefault(rule, 0)
    result.mask = np.zeros(window, dtype=bool)
    result.mask[box] = kept
    return result


def _far(points: np.ndarray, main_at: np.ndarray, kept: np.ndarray, distance_m: float) -> np.ndarray:
    """(H, W) bool: the pixels of ``kept`` whose point (``points`` (H, W, 3) C-contiguous) lies
    farther than ``distance_m`` from the median point of the main surface (``main_at``: its flat
    pixel indices). A coordinate at a time: np.median(axis=0) and the offsets, each contiguous."""
    at = np.flatnonzero(kept)
    centre = [np.median(np.take(points, main_at * 3 + j)) for j in range(3)]
    coords = [np.take(points, at * 3 + j) for j in range(3)]
    far = np.zeros_like(kept)
    # None lies farther than the farthest corner of their box: the margin covers far more than
    # the rounding of either length.
    corner = [max(c.max() - m, m - c.min()) for c, m in zip(coords, centre)]
    if sqrt(sum(x * x for x in corner)) * (1 + 1e-9) <= distance_m:
        return far
    far.ravel()[at] = _length(*(c - m for c, m in zip(coords, centre))) > distance_m
    return far


def _minus(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``points`` (..., 3) − ``origin`` (3,), C-contiguous, a coordinate at a time: numpy broadcasts
    a 3-vector over rows at several times the cost."""
    out = np.empty(points.shape)
    for j in range(3):
        np.subtract(points[..., j], origin[j], out=out[..., j])
    return out


def _length(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The lengths of vectors of coordinates ``x, y, z`` (...) as np.linalg.norm(axis=-1) takes
    them from the vectors (its sum over the last axis adds in this order), without its reduction
    over three entries at a time."""
    return np.sqrt((x * x + y * y) + z * z)


def _rays(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """K's pixel rays (z = 1) as the x of each column's (W,) and the y of each row's (H,)."""
    return replace(K, height=1).pixel_rays()[0, :, 0], replace(K, width=1).pixel_rays()[:, 0, 1]


def _points(depth_m: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(H, W, 3) C-contiguous camera-frame points of ``depth_m`` (H, W): the pixel rays, x (W,)
    by column and y (H,) by row, times the depth."""
    points = np.empty(depth_m.shape + (3,))
    np.multiply(x, depth_m, out=points[..., 0])
    np.multiply(y[:, None], depth_m, out=points[..., 1])
    points[..., 2] = depth_m  # the ray's z, 1, times the depth
    return points


def _jump(z: np.ndarray, config: CleanConfig) -> np.ndarray:
    return config.jump_m + config.jump_per_m2 * z ** 2


def _smooth(za: np.ndarray, zb: np.ndarray, config: CleanConfig) -> np.ndarray:
    """Whether neighbouring depths ``za, zb`` lie on one surface: no jump between them."""
    return np.abs(za - zb) <= _jump(np.minimum(za, zb), config)


def _surfaces(depth_m: np.ndarray, keep: np.ndarray, config: CleanConfig) -> tuple[np.ndarray, int]:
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
    low, high = _window_extreme(z, radius, np.nan, np.fmin, np.fmax)
    # A pixel whose window spans no jump is smooth with its window's median, which lies within the
    # span (the rounded arithmetic of _smooth and _jump is monotone): only the others need the median.
    with np.errstate(invalid="ignore"):
        unsure = keep & ~(high - low <= _jump(low, config))
    at = np.flatnonzero(unsure)
    # The median of each window's depths on ``keep``, as np.nanmedian takes it with NaN off it: the
    # mean of the middle two of its ``count`` values, sorted (NaN sorts last).
    values = np.sort(_windows(z, radius, at, np.nan), axis=1)
    count = _windows(keep, radius, at, False).sum(axis=1, keepdims=True)
    median = 0.5 * (np.take_along_axis(values, (count - 1) // 2, 1) + np.take_along_axis(values, count // 2, 1))
    outlier = np.zeros_like(keep)
    outlier.ravel()[at] = ~_smooth(np.take(depth_m, at), median[:, 0], config)
    if not outlier.any():
        return unsure
    # Only a window with an outlier in it loses a depth: elsewhere its extremes over the rest of
    # ``keep`` are those over ``keep``, and the band is where the window spans a jump.
    rest = keep & ~outlier
    redo = np.flatnonzero(_grow(outlier, radius) & rest)
    depth, on = _windows(depth_m, radius, redo, 0.0), _windows(rest, radius, redo, False)
    near, far = np.where(on, depth, np.inf).min(axis=1), np.where(on, depth, -np.inf).max(axis=1)
    band = unsure.copy()
    band.ravel()[redo] = far - near > _jump(near, config)
    return band


def _windows(a: np.ndarray, radius: int, at: np.ndarray, fill) -> np.ndarray:
    """(K, (2 radius + 1)²): the values of ``a`` (H, W) in the window of each flat pixel index
    ``at`` (K,), row by row, with ``fill`` beyond the image."""
    h, w = a.shape
    offsets = np.arange(-radius, radius + 1)
    rows = (at // w)[:, None, None] + offsets[:, None]
    cols = (at % w)[:, None, None] + offsets
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    values = np.take(a, np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1))
    return np.where(inside, values, fill).reshape(len(at), len(offsets) ** 2)


def _grow(mask: np.ndarray, px: int) -> np.ndarray:
    """model.data.masks.grow: dilation of ``mask`` (H, W) bool by a (2 px + 1)² square, by runs of
    ORs (scipy's filters work in float, at several times the cost)."""
    return _window_extreme(mask, px, False, np.maximum)[0]


def _window_extreme(a: np.ndarray, radius: int, fill, *extremes: np.ufunc) -> tuple[np.ndarray, ...]:
    """(H, W) each: every one of ``extremes`` (np.maximum, np.fmin, np.fmax: idempotent) of ``a``
    (H, W) over each pixel's (2 radius + 1)² window, the window clipped to the image; ``fill``,
    which they pass over (False for np.maximum of bools, NaN for np.fmin and np.fmax), stands in
    beyond it."""
    padded = np.full((a.shape[0] + 2 * radius, a.shape[1] + 2 * radius), fill, dtype=a.dtype)
    padded[radius:radius + a.shape[0], radius:radius + a.shape[1]] = a
    out = []
    for extreme in extremes:
        run = padded
        for axis in (0, 1):
            run = _run_extreme(run, radius, axis, extreme)
        out.append(run)
    return tuple(out)


def _run_extreme(a: np.ndarray, radius: int, axis: int, extreme: np.ufunc) -> np.ndarray:
    """``extreme`` of ``a`` over every 2 radius + 1 consecutive entries along ``axis`` (which gets
    2 radius shorter): from runs doubled in length, each the extreme of two of the last; the final
    two may overlap, which an idempotent ``extreme`` allows."""
    n, length = a.shape[axis] - 2 * radius, 2 * radius + 1

    def part(run: np.ndarray, start: int, stop: int) -> np.ndarray:
        return run[(slice(None),) * axis + (slice(start, stop),)]

    run, span = a, 1
    while 2 * span <= length:
        run = extreme(part(run, 0, run.shape[axis] - span), part(run, span, run.shape[axis]))
        span *= 2
    return extreme(part(run, 0, n), part(run, length - span, length - span + n))


def _components(depth_m: np.ndarray, keep: np.ndarray, config: CleanConfig, smooth: bool) -> np.ndarray:
    """(H, W) int labels of the smooth 4-connected surfaces of ``keep``, -1 off it, numbered in the
    order of their first pixels. ``smooth``: every 4-neighbour pair of ``keep`` is known to be
    smooth, as off an edge band, where no pixel's window spans a jump (the rounded arithmetic of
    _smooth and _jump is monotone, for finite depths).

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
    grid[::2, 1::2] = keep[:, :-1] & keep[:, 1:] & _smooth(depth_m[:, :-1], depth_m[:, 1:], config)
    grid[1::2, ::2] = keep[:-1] & keep[1:] & _smooth(depth_m[:-1], depth_m[1:], config)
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
    smooth = inside & np.take((band | (labels >= 0)).ravel(), at_step) & _smooth(own_z, step_z, config)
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


def _going_on(plane: _Plane, mask: np.ndarray, valid: np.ndarray, origin: tuple[int, int]) -> np.ndarray:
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
    at = np.flatnonzero(valid | (_grow(mask, 1) & ~mask))
    on.ravel()[at] = holds(at)
    if not (on & valid).any():
        return np.zeros_like(valid)
    parts = label(on, structure=np.ones((3, 3), dtype=bool))[0]
    out = np.unique(parts[on & ~mask])
    return valid & np.isin(parts, out[out > 0])


def _neighbour_pairs(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every 4-neighbour pair of a pixel where ``first`` (H, W) bool holds and one where ``second``
    holds, as flat pixel indices ``(E,), (E,)``."""
    w = first.shape[1]
    a, b = [], []
    for this, that, step in ((np.s_[:, :-1], np.s_[:, 1:], 1), (np.s_[:-1, :], np.s_[1:, :], w)):
        width = first[this].shape[1]
        for x, y, sign in ((this, that, 1), (that, this, -1)):
            # Flat indices in the (H, width) slice, to the image's, of the pair's pixel in ``this``,
            # its other one ``step`` on.
            at = np.flatnonzero(first[x] & second[y])
            at += (at // width) * (w - width) + (0 if sign > 0 else step)
            a.append(at)
            b.append(at + sign * step)
    return np.concatenate(a), np.concatenate(b)


def _rims(depth_m: np.ndarray, labels: np.ndarray, main_at: np.ndarray, others: dict[int, np.ndarray],
          edges: tuple[np.ndarray, np.ndarray], mask: np.ndarray, outside: np.ndarray, diameter_m: float,
          config: CleanConfig) -> set[int]:
    """Labels of the surfaces that touch the main one and are thin, behind it where they touch,
    more than ``rim_gap`` diameters behind it by their median depth, and go on without a depth
    edge into ``outside`` (H, W) bool, what is known not to be the object (the ``rim`` rule).
    ``main_at``, ``others``: :func:`_pixels_of`; ``edges``: :func:`_neighbour_pairs` of the main
    surface and the others."""
    z, size = depth_m.ravel(), labels.max() + 1
    at_main, at_other = edges
    beside = labels.ravel()[at_other]
    farther = np.bincount(beside, weights=z[at_other] > z[at_main], minlength=size)
    behind = farther > 0.5 * np.bincount(beside, minlength=size)
    at_surface, at_outside = _neighbour_pairs(labels >= 0, outside)
    smooth = _smooth(z[at_surface], z[at_outside], config)
    surface = labels.ravel()[at_surface]
    goes_on = np.bincount(surface, weights=smooth, minlength=size) > 0.5 * np.bincount(surface, minlength=size)
    candidates = np.flatnonzero(behind & goes_on).tolist()
    if not candidates:
        return set()
    main_depth = np.median(np.take(depth_m, main_at))
    deep = [label for label in candidates
            if np.median(np.take(depth_m, others[label])) > main_depth + config.rim_gap * diameter_m]
    if not deep:
        return set()
    # Thin: no pixel deeper inside the mask (Euclidean pixels to the nearest pixel off it) than
    # ``rim_ratio`` of the main surface's deepest. The chessboard depth, a fraction of the cost, is
    # within √2 of the Euclidean below it, which settles most surfaces (margins for the rounding).
    rims, unsure = set(), deep
    if not mask.all():
        board = distance_transform_cdt(mask, metric="chessboard")
        thin = config.rim_ratio * np.take(board, main_at).max()
        deepest = {label: np.take(board, others[label]).max() for label in deep}
        rims = {label for label in deep if sqrt(2) * deepest[label] * (1 + 1e-9) <= thin * (1 - 1e-9)}
        unsure = [label for label in deep
                  if label not in rims and deepest[label] * (1 - 1e-9) <= sqrt(2) * thin * (1 + 1e-9)]
    if unsure:
        inside = distance_transform_edt(mask)
        thin = config.rim_ratio * np.take(inside, main_at).max()
        rims |= {label for label in unsure if np.take(inside, others[label]).max() <= thin}
    return rims


def _pixels_of(labels: np.ndarray, main: int) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The flat pixel indices of the main surface (M,) and of every other surface (label → (K,), by
    label), each in image order, as ``labels == label`` has them."""
    flat = labels.ravel()
    at = np.flatnonzero((flat >= 0) & (flat != main))
    at = at[np.argsort(flat[at], kind="stable")]
    others, starts = np.unique(flat[at], return_index=True)
    return np.flatnonzero(flat == main), dict(zip(others.tolist(), np.split(at, starts[1:])))


def _close_to(points: np.ndarray, main_at: np.ndarray, others: dict[int, np.ndarray], distance_m: float,
              known: set[int], sample: int = 2000) -> set[int]:
    """Labels of the surfaces with a point within ``distance_m`` of the main surface's points, and
    ``known``, labels taken as such unmeasured. ``points`` (H, W, 3) C-contiguous; ``main_at``,
    ``others``: :func:`_pixels_of`."""
    from scipy.spatial import cKDTree

    if not others:
        return set(known)
    rng = np.random.default_rng(0)
    if len(main_at) > sample:
        main_at = main_at[rng.choice(len(main_at), sample, replace=False)]
    # Every surface draws its sample in turn, measured or not, so that the next draws what it always has.
    queries = []
    for surface, own in others.items():
        if len(own) > 200:
            own = own[rng.choice(len(own), 200, replace=False)]
        if surface not in known:
            queries.append((surface, own))
    close = set(known)
    if queries:
        flat_points = points.reshape(-1, 3)
        # The tree's shape and a bound on the search change no distance found within the bound.
        tree = cKDTree(np.take(flat_points, main_at, axis=0), balanced_tree=False, compact_nodes=False)
        counts = np.array([len(own) for _, own in queries])
        nearest = tree.query(np.take(flat_points, np.concatenate([own for _, own in queries]), axis=0), k=1,
                             distance_upper_bound=2 * distance_m + 1e-6)[0]
        nearest = np.minimum.reduceat(nearest, np.cumsum(counts) - counts)
        close.update(surface for (surface, _), d in zip(queries, nearest.tolist()) if d <= distance_m)
    return close


def _beyond_background(depth_m: np.ndarray, labels: np.ndarray, main_at: np.ndarray, others: dict[int, np.ndarray],
                       plane: _Plane | None, attached: set[int], origin: tuple[int, int], config: CleanConfig,
                       samples: int = 24) -> set[int]:
    """Labels of surfaces apart from the main one with background between them: on the image line from
    the surface's centre to the main surface's nearest pixel, most pixels off the mask with depth
    lie on the support ``plane`` (None: there is none) or behind both ends by more than the jump.
    ``main_at``, ``others``: :func:`_pixels_of`.

    ``origin``: the (row, column) in the cleaning window of these arrays' first pixel; the lines
    are drawn in window pixels, where a centre's rounding is what it has always been. All the
    surfaces are measured at once, each as np.argmin and np.linalg.norm would on its own."""
    apart = [label for label in others if label not in attached]
    if not apart:
        return set()
    w = labels.shape[1]
    sizes = np.array([len(others[label]) for label in apart])
    starts = np.cumsum(sizes) - sizes
    at = np.concatenate([others[label] for label in apart])
    rows, cols = at // w + origin[0], at % w + origin[1]
    # Each surface's centre: its first pixel nearest its mean (the integer coordinates' sums, and
    # so the means, are exact).
    group = np.repeat(np.arange(len(apart)), sizes)
    dr = rows - (np.add.reduceat(rows, starts) / sizes)[group]
    dc = cols - (np.add.reduceat(cols, starts) / sizes)[group]
    distance = np.sqrt(dr * dr + dc * dc)
    nearest = np.flatnonzero(distance == np.minimum.reduceat(distance, starts)[group])
    nearest = nearest[np.unique(group[nearest], return_index=True)[1]]
    centre = np.stack([rows[nearest], cols[nearest]], axis=1)  # (L, 2)
    # Each one's anchor: the first main pixel in image order of the nearest; the squared lengths are
    # exact integers, and their square roots, which np.linalg.norm would compare, are as far apart.
    # All the nearest lie on the main surface's edge: a main pixel whose 4-neighbours are all main
    # has one nearer, a step towards the centre.
    main = np.zeros(labels.shape, dtype=bool)
    main.ravel()[main_at] = True
    inner = main.copy()
    inner[1:] &= main[:-1]
    inner[:-1] &= main[1:]
    inner[:, 1:] &= main[:, :-1]
    inner[:, :-1] &= main[:, 1:]
    edge = np.flatnonzero(main & ~inner)
    main_rows, main_cols = edge // w + origin[0], edge % w + origin[1]
    squared = (main_rows - centre[:, :1]) ** 2 + (main_cols - centre[:, 1:]) ** 2  # (L, E)
    closest = np.argmin(squared, axis=1)
    anchor = np.stack([main_rows[closest], main_cols[closest]], axis=1)
    steps = np.linspace(0.0, 1.0, samples)[:, None]
    line = np.rint(centre[:, None] + steps * (anchor - centre)[:, None]).astype(int) - origin  # (L, S, 2)
    off = labels[line[..., 0], line[..., 1]] < 0
    between = line[off]  # (B, 2), line by line
    line_of = np.repeat(np.arange(len(apart)), off.sum(axis=1))
    z = depth_m[between[:, 0], between[:, 1]]
    ends = np.maximum(depth_m[centre[:, 0] - origin[0], centre[:, 1] - origin[1]],
                      depth_m[anchor[:, 0] - origin[0], anchor[:, 1] - origin[1]])
    background = z > (ends + _jump(ends, config))[line_of]
    if plane is not None:
        background |= plane.holds(between[:, 0] + origin[0], between[:, 1] + origin[1])
    seen = z > 0
    count = np.bincount(line_of, weights=seen, minlength=len(apart))
    behind = np.bincount(line_of, weights=background & seen, minlength=len(apart))
    with np.errstate(invalid="ignore"):
        return {label for label, many in zip(apart, (behind / count > 0.5).tolist()) if many}


@dataclass(frozen=True)
class _Plane:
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
        tolerance of the plane and face as it does (:func:`_normals`). Each pixel's answer is the
        one it has over the whole window, asked wherever the rules need it."""
        at = (rows - self.origin[0]) * self.points.shape[1] + (cols - self.origin[1])
        points = np.take(self.points.reshape(-1, 3), at, axis=0)
        z = points[:, 2]
        tolerance = self.config.plane_tolerance_m * (1.0 + z ** 2)
        near = (z > 0) & (np.abs(_rows_dot(_minus(points, self.centroid), self.normal)) < tolerance)
        on = np.flatnonzero(near)
        normals = _normals(self.points, np.take(at, on), self.span)
        near[on] = np.abs(_rows_dot(normals, self.normal)) >= self.config.plane_normal_cos
        return near


def _rows_dot(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(K,): ``v`` (K, 3) @ ``n`` (3,), each row as numpy's matrix-vector product computes it over
    an image's rows (BLAS gemv); of a single row it would take a plain dot product, which rounds
    otherwise."""
    if len(v) == 1:
        return (np.repeat(v, 2, axis=0) @ n)[:1]
    return v @ n


def _support_plane(depth_m: np.ndarray, mask: np.ndarray, rays: tuple[np.ndarray, np.ndarray],
                   box: tuple[slice, slice], config: CleanConfig, span: int = 4) -> _Plane | None:
    """The dominant plane of the ring around the mask, ``depth_m``, ``mask`` (H, W), at least
    ``plane_min_inliers`` of it, found by RANSAC; None if the ring has no such plane.
    ``rays``: :func:`_rays`; ``box``: the part of the window the rules ask about."""
    x, y = rays
    inner, outer = config.plane_ring_px
    ring = np.flatnonzero(_grow(mask, outer) & ~_grow(mask, inner) & (depth_m > 0))
    if len(ring) < 30:
        return None
    rng = np.random.default_rng(config.seed)
    if len(ring) > 2000:
        ring = np.take(ring, rng.choice(len(ring), 2000, replace=False))
    rows, cols = np.divmod(ring, mask.shape[1])
    z = np.take(depth_m, ring)
    ring_points = np.stack([x[cols] * z, y[rows] * z, z], axis=1)
    tolerance = config.plane_tolerance_m * (1.0 + z ** 2)
    best = _ransac(ring_points, tolerance, rng, config.plane_iterations)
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
    points = _points(depth_m[reach], x[reach[1]], y[reach[0]])
    return _Plane(n, centroid, points, (reach[0].start, reach[1].start), config, span)


def _ransac(points: np.ndarray, tolerance: np.ndarray, rng: np.random.Generator,
            iterations: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The unit normal (3,) and a point (3,) of the plane through the first of ``iterations``
    random triples of ``points`` (N, 3) that has the most of them within ``tolerance`` (N,) of it;
    None when no plane has any. The triples are drawn one after another, as a loop over them would."""
    triples = np.array([rng.choice(len(points), 3, replace=False) for _ in range(iterations)])
    p = points[triples]  # (I, 3, 3)
    n = np.stack(_cross((p[:, 1] - p[:, 0]).T, (p[:, 2] - p[:, 0]).T), axis=-1)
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


def _cross(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """The coordinates of a × b from those of a and b (each (N,)), by np.cross's arithmetic."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def _normals(points: np.ndarray, at: np.ndarray, span: int) -> np.ndarray:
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
    n = _cross(tangents[0], tangents[1])
    norm = _length(*n)
    return np.stack([np.where(norm > 0, c / np.maximum(norm, 1e-12), 0.0) for c in n], axis=-1)
