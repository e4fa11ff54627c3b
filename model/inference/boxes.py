"""From a 2D detector's box to the object's pixels, by depth alone.

A box holds the object and whatever else its rectangle takes in: the table or bin it stands in,
the scene behind, neighbours at its edges, an occluder in front. ``segment_boxes`` keeps the
object's part of each box of a frame, the frame's boxes together:

1. ``claimed``: pixels that another query's mask claims are the other object's.
2. ``plane``: pixels on a plane that goes on beyond the box. Two kinds: the frame's dominant plane
   outside every box (the table, :func:`frame_plane`), and up to ``box_planes`` planes fitted in the
   box whose pixels, facing as the plane does, run on without a break to farther than
   ``plane_reach`` of the box's side outside it (a bin's wall, the floor, a shelf's back): the box is
   the box of what is seen of the object, so the object's own faces end near its edges.
3. ``far``: pixels deeper than the object can be. Its visible pixels span the box, and no view of
   a body of diameter d is wider than d, so its nearest point lies within ``d f / s`` of the
   camera (s the box's larger side in pixels, f the focal length), and none of its points deeper
   than that plus d; ``depth_margin`` allows for a detector's box a little too small.
4. ``shared``: pixels that overlapping boxes both keep go to one of them (:func:`_owners`), by the
   smooth surfaces of the frame's kept pixels
   (:func:`model.inference.clean.surfaces.label_surfaces`): to the box that holds all of a
   surface, else to the box with a settled pixel nearest in the image.
5. ``surface``: of a box's pixels, those within ``diameter_margin`` diameters of a main surface's
   median point. The main surface is, of the ``main_candidates`` largest weighted towards the
   box's centre, the one whose part spans the box best: what is seen of the object reaches the
   box's four sides, an occluder in front of it or a neighbour need not. Every point of the object
   lies within its diameter of every other, so of those pixels only the ones within
   ``1 + reach_margin`` diameters of all of the main surface's outermost points stay
   (:func:`within_reach`): the main surface's median point alone leaves a diameter's room on the
   side away from its far edge, where the floor under the object or a neighbour shows. With
   ``drop_occluders``, the surfaces in front of the main one go too: an occluder the box takes
   in, within a diameter of the object but nearer the camera by a depth jump, along their common
   edge where the two meet in the image, or, where they do not and it is the smaller, than nearly
   all of the main surface (:func:`_occluders`).

The result is each box's mask, which then goes through the usual cleaning
(:mod:`model.inference.clean`), and its candidates, the pixels steps 1-3 left: where objects touch
without a depth edge, as a box on a block of wood, one smooth surface runs over both and the image
alone cannot share it out; the second look shares the candidates out by the first estimates' poses
(:func:`model.inference.second_look.shared_clouds`).

Example:
    >>> depth = np.full((60, 80), 1.0)  # a wall 1 m ahead
    >>> depth[20:40, 30:50] = 0.6  # a 0.1 m square in front of it
    >>> K = CameraIntrinsics(300.0, 300.0, 40.0, 30.0, 80, 60)
    >>> mask = segment_boxes(depth, K, [Box(25, 15, 30, 30)], [0.15])[0]
    >>> int(mask.sum()), bool(mask[20:40, 30:50].all())
    (400, True)
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
from scipy.ndimage import distance_transform_edt, label

from model.data.pointcloud import CameraIntrinsics, backproject
from model.inference.clean.config import CleanConfig
from model.inference.clean.geometry import axis_rays, cross, lengths, point_map, rows_dot
from model.inference.clean.plane import surface_normals
from model.inference.clean.surfaces import depth_jump, label_surfaces
from model.inference.clean.windows import bbox_window, grow

BOX_STEPS = ("claimed", "plane", "far", "surface")  # and ``shared``, BoxSegment.shared


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in pixels: top-left corner (``x`` column, ``y`` row) and size, BOP's
    ``bbox_visib`` ``[x, y, width, height]``."""

    x: int
    y: int
    width: int
    height: int

    def clipped(self, width: int, height: int) -> Box | None:
        """The part of the box inside a ``width`` × ``height`` image; None when none is."""
        left, top = max(self.x, 0), max(self.y, 0)
        right, bottom = min(self.x + self.width, width), min(self.y + self.height, height)
        if right <= left or bottom <= top:
            return None
        return Box(left, top, right - left, bottom - top)

    @property
    def slices(self) -> tuple[slice, slice]:
        """Row and column slices of the box (inside the image)."""
        return slice(self.y, self.y + self.height), slice(self.x, self.x + self.width)

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) bool, the box filled."""
        out = np.zeros(shape, dtype=bool)
        out[self.slices] = True
        return out

    def iou(self, other: Box) -> float:
        """Intersection over union of the two boxes' pixels."""
        w = min(self.x + self.width, other.x + other.width) - max(self.x, other.x)
        h = min(self.y + self.height, other.y + other.height) - max(self.y, other.y)
        inter = max(w, 0) * max(h, 0)
        return inter / (self.width * self.height + other.width * other.height - inter)


@dataclass(frozen=True)
class BoxConfig:
    """The steps of :mod:`model.inference.boxes`. ``depth_margin``: the share by which the box may
    be smaller than the object's visible extent (``far``); ``plane_reach``: how far beyond the box,
    in its larger side, a plane of it must go on to be background, of at most ``box_planes`` planes
    each holding at least ``min_plane_share`` of the box's pixels (``plane``); ``main_candidates``
    surfaces tried as the main one, their spans compared in steps of ``span_step``, and
    ``diameter_margin`` diameters from its median point kept, and of them, where ``reach_margin``
    is not None, those within ``1 + reach_margin`` diameters of all of the main surface's
    outermost points, less the surfaces in front of it where ``drop_occluders`` (``surface``);
    ``centre_sigma``: the centre weight's spread, in halves of the box's sides; ``surfaces``: the
    depth jumps that separate surfaces and the plane tolerances (the mask cleaning's)."""

    depth_margin: float = 0.3
    plane_reach: float = 0.2
    box_planes: int = 3
    min_plane_share: float = 0.05
    main_candidates: int = 4
    span_step: float = 0.1
    diameter_margin: float = 1.0
    # The slack on the object's diameter for the sensor's noise and a main surface's stray pixels.
    reach_margin: float | None = 0.1
    centre_sigma: float = 0.5
    drop_occluders: bool = True
    surfaces: CleanConfig = CleanConfig()

    def __post_init__(self) -> None:
        for name in ("depth_margin", "diameter_margin", "centre_sigma", "plane_reach", "min_plane_share"):
            if not getattr(self, name) > 0:
                raise ValueError(f"box {name} must be > 0, got {getattr(self, name)}")
        if self.reach_margin is not None and not self.reach_margin >= 0:
            raise ValueError(f"box reach_margin must be >= 0 or None, got {self.reach_margin}")


@dataclass
class BoxSegment:
    """What the segmentation of one box kept: ``mask (H, W)`` bool, ``valid`` the box's pixels
    with depth, ``dropped`` the pixels each step of BOX_STEPS removed, ``shared`` those another
    overlapping box took; ``candidates (H, W)`` bool, the pixels the box may hold, before the
    frame's boxes shared them out."""

    mask: np.ndarray
    valid: int
    dropped: dict[str, int]
    shared: int = 0
    candidates: np.ndarray | None = None


def segment_boxes(depth_m: np.ndarray, intrinsics: CameraIntrinsics, boxes: Sequence[Box],
                  diameters_m: Sequence[float], claimed: np.ndarray | None = None,
                  config: BoxConfig = BoxConfig()) -> list[np.ndarray]:
    """One (H, W) bool mask per box of ``boxes`` (each inside the image of ``depth_m (H, W)``
    metres, 0: no measurement): the pixels of the object of diameter ``diameters_m[i]``.
    ``claimed (H, W)`` bool: pixels the frame's masks give to other objects."""
    return [s.mask for s in segment_boxes_in_detail(depth_m, intrinsics, boxes, diameters_m, claimed, config)]


def segment_boxes_in_detail(depth_m: np.ndarray, intrinsics: CameraIntrinsics, boxes: Sequence[Box],
                            diameters_m: Sequence[float], claimed: np.ndarray | None = None,
                            config: BoxConfig = BoxConfig()) -> list[BoxSegment]:
    """:func:`segment_boxes` with what each step dropped."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    free = depth_m > 0
    if claimed is not None:
        free &= ~claimed
    support = frame_plane(depth_m, intrinsics, boxes, config.surfaces)
    segments = [_candidates(depth_m, free, intrinsics, b, d, support, config) for b, d in zip(boxes, diameters_m)]
    union = np.any([s.mask for s in segments], axis=0) if segments else np.zeros(depth_m.shape, dtype=bool)
    if not union.any():
        return segments
    window = bbox_window(union, 0)
    labels = np.full(depth_m.shape, -1, dtype=np.int64)
    labels[window] = label_surfaces(depth_m[window], union[window], config.surfaces)[0]
    points = point_map(depth_m, *axis_rays(intrinsics))
    at = np.flatnonzero(labels.ravel() >= 0)
    owner = _owners(np.stack([s.mask.ravel()[at] for s in segments]), labels.ravel()[at], at, boxes,
                    points.reshape(-1, 3), depth_m.shape)
    for i, (segment, box, diameter) in enumerate(zip(segments, boxes, diameters_m)):
        candidates = np.count_nonzero(segment.candidates)
        mine = np.zeros(depth_m.shape, dtype=bool)
        mine.ravel()[at[owner == i]] = True
        inner = box.slices
        segment.shared = int(np.count_nonzero(segment.candidates[inner] & (labels[inner] >= 0) & ~mine[inner]))
        segment.mask = _main_part(mine, labels, points, box, diameter, config)
        segment.dropped["surface"] = candidates - segment.shared - int(np.count_nonzero(segment.mask))
    return segments


@dataclass(frozen=True)
class FramePlane:
    """The frame's dominant plane: unit ``normal`` (3,) through ``centroid`` (3,) m."""

    normal: np.ndarray
    centroid: np.ndarray

    def distances(self, points: np.ndarray) -> np.ndarray:
        """(...,) distances of ``points (..., 3)`` m from the plane."""
        return np.abs((points - self.centroid) @ self.normal)


def frame_plane(depth_m: np.ndarray, intrinsics: CameraIntrinsics, boxes: Sequence[Box], config: CleanConfig,
                stride: int = 4, min_share: float = 0.3) -> FramePlane | None:
    """The dominant plane of the frame's pixels outside every box (on a grid of ``stride``): the
    table or floor the objects stand on, found by RANSAC; None where it holds under ``min_share``
    of them."""
    outside = np.zeros(depth_m.shape, dtype=bool)
    outside[::stride, ::stride] = True
    for b in boxes:
        outside[b.slices] = False
    points = backproject(depth_m, outside, intrinsics)
    if len(points) < 30:
        return None
    tolerance = config.plane_tolerance_m * (1.0 + points[:, 2] ** 2)
    best = fit_plane(points, tolerance, np.random.default_rng(config.seed), 2 * config.plane_iterations)
    if best is None:
        return None
    plane = FramePlane(*best)
    if np.count_nonzero(plane.distances(points) < tolerance) < min_share * len(points):
        return None
    return plane


def _candidates(depth_m: np.ndarray, free: np.ndarray, intrinsics: CameraIntrinsics, box: Box,
                diameter: float, support: FramePlane | None, config: BoxConfig) -> BoxSegment:
    """The box's pixels that may be its object's: steps ``claimed``, ``plane`` and ``far``."""
    shape = depth_m.shape
    inner = box.slices
    valid = np.count_nonzero(depth_m[inner] > 0)
    dropped = dict.fromkeys(BOX_STEPS, 0)
    keep = free[inner].copy()
    dropped["claimed"] = valid - int(np.count_nonzero(keep))
    # A plane that goes on far beyond the box is not the object's: work on the box grown by that reach.
    reach = int(np.ceil(config.plane_reach * max(box.width, box.height)))
    pad = reach + 2
    rows = slice(max(box.y - pad, 0), min(box.y + box.height + pad, shape[0]))
    cols = slice(max(box.x - pad, 0), min(box.x + box.width + pad, shape[1]))
    rays = axis_rays(replace(intrinsics, cx=intrinsics.cx - cols.start, cy=intrinsics.cy - rows.start,
                             width=cols.stop - cols.start, height=rows.stop - rows.start))
    window = point_map(depth_m[rows, cols], *rays)
    at = (slice(box.y - rows.start, box.y - rows.start + box.height),
          slice(box.x - cols.start, box.x - cols.start + box.width))
    points = window[at]
    tolerance = config.surfaces.plane_tolerance_m * (1.0 + window[..., 2] ** 2)
    gone = np.zeros_like(keep)
    if support is not None:
        gone |= support.distances(points) < tolerance[at]
    beyond = np.ones(window.shape[:2], dtype=bool)
    beyond[max(at[0].start - reach, 0):at[0].stop + reach, max(at[1].start - reach, 0):at[1].stop + reach] = False
    gone |= _planes_going_on(window, keep & ~gone, at, beyond, tolerance, config)
    gone &= keep
    dropped["plane"] = int(np.count_nonzero(gone))
    keep &= ~gone
    focal = max(intrinsics.fx, intrinsics.fy)
    deepest = diameter * focal / max(box.width, box.height) * (1.0 + config.depth_margin) + diameter
    far = keep & (depth_m[inner] > deepest)
    dropped["far"] = int(np.count_nonzero(far))
    keep &= ~far
    mask = np.zeros(shape, dtype=bool)
    mask[inner] = keep
    return BoxSegment(mask, valid, dropped, candidates=mask)


def fit_plane(points: np.ndarray, tolerance: np.ndarray, rng: np.random.Generator, iterations: int,
              sample: int = 1000) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC: the unit normal (3,) and a point (3,) of the plane through random triples of
    ``points (N, 3)`` that has the most of (a sample of ``sample``) within ``tolerance (N,)``,
    refitted to them by least squares; None when none has any."""
    if len(points) > sample:
        pick = rng.choice(len(points), sample, replace=False)
        points, tolerance = points[pick], tolerance[pick]
    p = points[rng.integers(0, len(points), (iterations, 3))]  # (I, 3, 3)
    u, v = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.stack(cross(u.T, v.T), axis=1)  # np.cross's arithmetic, without its checks, which cost more here
    norm = np.linalg.norm(n, axis=1)
    usable = norm > 1e-12  # a repeated point, or three on a line, spans no plane
    if not usable.any():
        return None
    n, p0 = n[usable] / norm[usable, None], p[usable, 0]
    inliers = np.abs(points @ n.T - (p0 * n).sum(axis=1)) < tolerance[:, None]  # (N, I)
    best = int(np.argmax(inliers.sum(axis=0)))
    chosen = points[inliers[:, best]]
    if len(chosen) < 3:
        return None
    centroid = chosen.mean(axis=0)
    spread = chosen - centroid
    # The normal is the scatter's least direction: its 3 × 3 matrix's, not an SVD of every point.
    return np.linalg.eigh(spread.T @ spread)[1][:, 0], centroid


def _planes_going_on(window: np.ndarray, keep: np.ndarray, at: tuple[slice, slice], beyond: np.ndarray,
                     tolerance: np.ndarray, config: BoxConfig) -> np.ndarray:
    """(h, w) bool, of the box's pixels ``keep``: those on a plane of them that goes on, without a
    break, to ``beyond`` (H, W) bool, the window's part farther than the reach from the box: a
    wall, a bin's side or the table, where an object's own faces end near its box. ``window (H, W,
    3)`` the points around the box, which lies at ``at`` in it; ``tolerance (H, W)`` m.

    Where a plane goes is followed on every second pixel of every second row, which is as
    connected for a plane wider than a few pixels and a quarter of the work; each box pixel is
    then tested against the plane itself."""
    gone = np.zeros_like(keep)
    left = keep.copy()
    rng = np.random.default_rng(config.surfaces.seed)
    grid = np.ascontiguousarray(window[::2, ::2])
    facing = np.flatnonzero(grid[..., 2] > 0)
    facing_points, facing_tolerance = grid.reshape(-1, 3)[facing], tolerance[::2, ::2].ravel()[facing]
    grid_beyond = beyond[::2, ::2]
    points, box_tolerance = window[at], tolerance[at]
    rows, cols = np.ogrid[at[0], at[1]]
    cell = (rows // 2) * grid.shape[1] + cols // 2  # (h, w): each box pixel's grid cell
    for _ in range(config.box_planes):
        r, c = np.nonzero(left)
        if len(r) < max(30, config.min_plane_share * np.count_nonzero(keep)):
            break
        best = fit_plane(points[r, c], box_tolerance[r, c], rng, config.surfaces.plane_iterations)
        if best is None:
            break
        n, p0 = best
        offset = p0 @ n
        on_box = left & (np.abs(points @ n - offset) < box_tolerance)
        if np.count_nonzero(on_box) < config.min_plane_share * np.count_nonzero(keep):
            break
        # Facing as the plane does, too: a slanted plane passes within tolerance of pixels all over
        # the scene, which would join the object's faces to the background.
        on = np.zeros(grid.shape[:2], dtype=bool)
        near = facing[np.abs(facing_points @ n - offset) < facing_tolerance]
        # The normals of the pixels near the plane alone: most of the window is not.
        on.ravel()[near] = np.abs(rows_dot(surface_normals(grid, near, 2), n)) >= config.surfaces.plane_normal_cos
        parts = label(on, structure=np.ones((3, 3), dtype=bool))[0]
        going = np.zeros(parts.max() + 1, dtype=bool)
        going[parts[grid_beyond & on]] = True
        going[0] = False  # off the plane
        gone |= on_box & np.take(going[parts].ravel(), cell)
        left &= ~on_box
    return gone


def _centre_weight(box: Box, rows: np.ndarray, cols: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian weight of pixels (``rows``, ``cols``), 1 at the box's centre, ``sigma`` halves of
    its sides wide."""
    dr = (rows + 0.5 - (box.y + box.height / 2)) / (sigma * box.height / 2)
    dc = (cols + 0.5 - (box.x + box.width / 2)) / (sigma * box.width / 2)
    return np.exp(-0.5 * (dr ** 2 + dc ** 2))


def _owners(keeps: np.ndarray, labels: np.ndarray, at: np.ndarray, boxes: Sequence[Box], points: np.ndarray,
            shape: tuple[int, int], sigma: float = 0.5) -> np.ndarray:
    """(N,) the box each candidate pixel goes to, of those whose candidates it is, ``keeps (B, N)``
    bool; ``labels (N,)`` its surface, ``at (N,)`` its flat index, ``points (H W, 3)``.

    A pixel one box wants is that box's. A contested one goes with its surface: to the box that
    holds all of the surface (the object a smooth surface belongs to lies inside its box; a
    surface that leaves a box is not that box's object alone), the one where the surface lies
    nearer the centre if several do; a surface that no one box holds is split, each pixel going to
    the box with a pixel settled by the first two rules nearest in the image."""
    count = keeps.sum(axis=0)
    owner = np.argmax(keeps, axis=0)
    contested = np.flatnonzero(count > 1)
    if not len(contested):
        return owner
    size = np.bincount(labels)
    rows, cols = np.divmod(at, shape[1])
    mean_r = np.bincount(labels, weights=rows) / np.maximum(size, 1)
    mean_c = np.bincount(labels, weights=cols) / np.maximum(size, 1)
    whole = np.stack([np.bincount(labels[k], minlength=len(size)) == size for k in keeps])  # (B, L)
    centred = np.stack([_centre_weight(b, mean_r, mean_c, sigma) for b in boxes])  # (B, L)
    surface = labels[contested]
    wants = keeps[:, contested]
    holds = wants & whole[:, surface]
    by_surface = np.argmax(np.where(holds, centred[:, surface], -1.0), axis=0)
    split = ~holds.any(axis=0)
    owner[contested] = by_surface
    if not split.any():
        return owner
    # The pixels each box has by now, from one box wanting them or holding their whole surface:
    # a split pixel goes to the box with one of them nearest in the image.
    settled = np.ones(len(at), dtype=bool)
    settled[contested[split]] = False
    asked = contested[split]
    distance = np.full((len(boxes), len(asked)), np.inf)
    for i in range(len(boxes)):
        ask = wants[i, split]
        core = settled & (owner == i)
        if ask.any() and not core.any():
            # A box inside another, on a surface that runs on into the other's: its object is the
            # part around its centre.
            core = keeps[i] & (_centre_weight(boxes[i], rows, cols, sigma) > np.exp(-0.5))
        if ask.any() and core.any():
            # A box's pixels all lie inside it: so does the nearest of them to any other.
            free = np.ones(shape, dtype=bool)
            free.ravel()[at[core]] = False
            field = np.full(shape, np.inf)
            field[boxes[i].slices] = distance_transform_edt(free[boxes[i].slices])
            distance[i, ask] = field.ravel()[at[asked[ask]]]
    owner[asked] = np.argmin(distance, axis=0)
    # A split pixel no box has a settled pixel for goes to the box it lies nearest the centre of.
    lost = ~np.isfinite(distance.min(axis=0))
    if lost.any():
        weight = np.stack([_centre_weight(b, rows[asked[lost]], cols[asked[lost]], sigma) for b in boxes])
        owner[asked[lost]] = np.argmax(np.where(wants[:, split][:, lost], weight, -1.0), axis=0)
    return owner


def _main_part(mine: np.ndarray, labels: np.ndarray, points: np.ndarray, box: Box, diameter: float,
               config: BoxConfig) -> np.ndarray:
    """(H, W) bool: of the pixels ``mine`` a box was given, the object's: the pixels within
    ``diameter_margin`` diameters of the median point of a main surface. The main surface is, of
    the largest few, the one whose pixels with those around it span the box best, then the one with
    most pixels weighted towards the box's centre: a detector's box is the box of what is seen of
    the object, which reaches its four sides, where an occluder in front of it or a neighbour need
    not. Of those, where ``config.reach_margin`` is set, the ones within reach of all of the main
    surface (:func:`within_reach`); the choice of the main surface is made without it, since a
    candidate's reach would shrink its span. With ``config.drop_occluders``, less the surfaces in
    front of the main one (:func:`_occluders`)."""
    # A box's pixels all lie inside it: finding them there skips the rest of the frame.
    rows, cols = np.nonzero(mine[box.slices])
    if not len(rows):
        return mine
    rows += box.y
    cols += box.x
    own = labels[rows, cols]
    weight = np.bincount(own, weights=_centre_weight(box, rows, cols, config.centre_sigma))
    x, y, z = np.ascontiguousarray(points[rows, cols].T)  # each (N,): the medians go along one row each
    best, keep, chosen = None, None, None
    for main in np.argsort(weight)[::-1][: config.main_candidates]:
        if weight[main] <= 0:
            break
        on_main = own == main
        near = (lengths(x - np.median(x[on_main]), y - np.median(y[on_main]), z - np.median(z[on_main]))
                <= config.diameter_margin * diameter) | on_main
        r, c = rows[near], cols[near]
        span = min((r.max() - r.min() + 1) / box.height, 1.0) * min((c.max() - c.min() + 1) / box.width, 1.0)
        score = (round(span / config.span_step), weight[main])
        if best is None or score > best:
            best, keep, chosen = score, near, main
    if config.reach_margin is not None and chosen is not None:
        kept = np.flatnonzero(keep)
        on_main = own[kept] == chosen
        inside = within_reach(np.stack([x[kept], y[kept], z[kept]], axis=1), on_main,
                              (1 + config.reach_margin) * diameter)
        keep[kept[~(inside | on_main)]] = False
    if config.drop_occluders and chosen is not None:
        keep &= ~np.isin(own, _occluders(own, rows, cols, chosen, points[..., 2], config))
    out = np.zeros_like(mine)
    out[rows[keep], cols[keep]] = True
    return out


# Unit directions along which a surface's outermost points are taken: the axes, the face and the body
# diagonals of a cube, (13, 3). Whatever the directions, a point of the body lies within its diameter
# of each such point; more directions only make the test tighter.
_REACH_DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1],
                              [0, 1, 1], [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], dtype=np.float64)
_REACH_DIRECTIONS /= np.linalg.norm(_REACH_DIRECTIONS, axis=1, keepdims=True)


def within_reach(points: np.ndarray, surface: np.ndarray, reach: float, quantile: float = 0.01,
                 min_points: int = 20) -> np.ndarray:
    """(N,) bool: which of ``points (N, 3)`` lie within ``reach`` of each of the outermost points of
    the ``surface (N,)`` bool subset, the surface's points at its ``quantile`` and ``1 - quantile``
    along each of 13 directions (26 points; the quantile keeps a stray pixel from standing for the
    surface's edge). A body of diameter ``reach`` that holds the surface lies within these bounds.
    Where the outermost points lie farther apart than ``reach`` the surface is not one body's
    (touching objects that one smooth surface runs over), and all points pass, as they do for a
    surface of fewer than ``min_points``.

    Example:
        >>> line = np.array([[x, 0.0, 0.0] for x in np.linspace(0.0, 0.06, 30)] + [[0.11, 0, 0], [-0.03, 0, 0]])
        >>> within_reach(line, np.arange(32) < 30, 0.1)[-2:].tolist()  # 0.11 m from one end, 0.09 from the other
        [False, True]
    """
    on = points[surface]
    if len(on) < min_points:
        return np.ones(len(points), dtype=bool)
    # (13, M), each direction's row contiguous for the selection. Term by term, not by a matrix
    # product: numpy's BLAS threads go on spinning after a product and slow the torch stages that
    # follow on the same cores.
    d = _REACH_DIRECTIONS
    along = d[:, :1] * on[:, 0] + d[:, 1:2] * on[:, 1] + d[:, 2:] * on[:, 2]
    k = int(quantile * len(on))
    low = np.argpartition(along, k, axis=1)[:, k]
    high = np.argpartition(along, len(on) - 1 - k, axis=1)[:, len(on) - 1 - k]
    ends = on[np.concatenate([low, high])]  # (26, 3)
    if np.linalg.norm(ends[:, None] - ends[None], axis=-1).max() > reach:
        return np.ones(len(points), dtype=bool)
    x, y, z = np.ascontiguousarray(points.T)
    # A point nearer the ends' centre than reach less their spread about it is within reach of
    # every end (the triangle inequality): only the others are measured against each end.
    centre = ends.mean(0)
    spread = np.linalg.norm(ends - centre, axis=1).max()
    out = lengths(x - centre[0], y - centre[1], z - centre[2]) <= reach - spread
    rest = np.flatnonzero(~out)
    x, y, z = x[rest], y[rest], z[rest]
    farthest = np.zeros(len(rest))
    for ex, ey, ez in ends:
        np.maximum(farthest, lengths(x - ex, y - ey, z - ez), out=farthest)
    out[rest] = farthest <= reach
    return out


def _occluders(own: np.ndarray, rows: np.ndarray, cols: np.ndarray, main: int, depth_m: np.ndarray,
               config: BoxConfig, min_px: int = 20, border: int = 5, front_share: float = 0.05,
               min_edge_px: int = 5) -> np.ndarray:
    """The labels of the surfaces, among the pixels ``rows, cols`` (N,) with surface labels ``own
    (N,)``, of at least ``min_px`` pixels that lie in front of the ``main`` surface: where the two
    meet in the image (each has ``min_edge_px`` pixels or more within ``border`` px of the other), the surface's
    median depth (``depth_m (H, W)``) on those pixels is nearer than the main one's by more than a
    depth jump; where they do not, it has fewer pixels than the main one and its median depth is
    nearer than the ``front_share`` quantile of the main surface's depths by more than a jump, in
    front of nearly all of it. An occluder that a box takes in is such a surface, whether it
    touches the object in the image or stands apart from it with the background showing between;
    a larger surface apart from the main one is more likely the object itself, the main one a
    fragment beside it. The object's faces that join the main one without a jump are one surface
    with it, and what lies behind the main surface is not dropped here: doing so cost more of the
    object than of the background (docs/evaluation.md, "Boxes and a segmenter's mask errors"). The
    object's own nearer parts that a depth edge parts from the main surface (a duck's head before
    its body) go too; they stay among the box's candidates, from which the second look takes back
    what the first estimate's poses explain. Keeping only surfaces that go on past the box lost
    accuracy (docs/history/2026-12-25.md)."""
    top, left = rows.min(), cols.min()
    local = np.full((rows.max() - top + 1, cols.max() - left + 1), -1, dtype=np.int64)
    local[rows - top, cols - left] = own
    z = depth_m[top:top + local.shape[0], left:left + local.shape[1]]
    on_main = local == main
    near_main = grow(on_main, border)
    front = np.quantile(z[on_main], front_share)
    front -= depth_jump(front, config.surfaces)
    labels, counts = np.unique(own, return_counts=True)
    main_count = np.count_nonzero(on_main)
    out = []
    for surface, count in zip(labels, counts):
        if count < min_px or surface == main:
            continue
        on = local == surface
        edge = on & near_main
        main_edge = on_main & grow(on, border)
        if np.count_nonzero(edge) >= min_edge_px and np.count_nonzero(main_edge) >= min_edge_px:
            main_depth = np.median(z[main_edge])
            nearer = np.median(z[edge]) < main_depth - depth_jump(main_depth, config.surfaces)
        else:
            nearer = count < main_count and np.median(z[on]) < front
        if nearer:
            out.append(surface)
    return np.array(out, dtype=own.dtype)
