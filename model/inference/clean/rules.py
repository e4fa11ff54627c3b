"""The rules over the mask's surfaces once they are labelled: which touch or come near the main
surface (attached), which lie apart from it with background between (``discontinuity``), which
are background seen past its silhouette (``rim``), and the points too far from it (``diameter``)."""
from __future__ import annotations

from math import sqrt

import numpy as np
from scipy.ndimage import distance_transform_cdt, distance_transform_edt

from model.inference.clean.config import CleanConfig
from model.inference.clean.geometry import lengths
from model.inference.clean.plane import Plane
from model.inference.clean.surfaces import depth_jump, same_surface
from model.inference.clean.windows import neighbour_pairs


def pixels_of(labels: np.ndarray, main: int) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The flat pixel indices of the main surface (M,) and of every other surface (label → (K,), by
    label), each in image order, as ``labels == label`` has them."""
    flat = labels.ravel()
    at = np.flatnonzero((flat >= 0) & (flat != main))
    at = at[np.argsort(flat[at], kind="stable")]
    others, starts = np.unique(flat[at], return_index=True)
    return np.flatnonzero(flat == main), dict(zip(others.tolist(), np.split(at, starts[1:])))


def close_to(points: np.ndarray, main_at: np.ndarray, others: dict[int, np.ndarray], distance_m: float,
             known: set[int], sample: int = 2000) -> set[int]:
    """Labels of the surfaces with a point within ``distance_m`` of the main surface's points, and
    ``known``, labels taken as such unmeasured. ``points`` (H, W, 3) C-contiguous; ``main_at``,
    ``others``: :func:`pixels_of`."""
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


def beyond_background(depth_m: np.ndarray, labels: np.ndarray, main_at: np.ndarray, others: dict[int, np.ndarray],
                      plane: Plane | None, attached: set[int], origin: tuple[int, int], config: CleanConfig,
                      samples: int = 24) -> set[int]:
    """Labels of surfaces apart from the main one with background between them: on the image line from
    the surface's centre to the main surface's nearest pixel, most pixels off the mask with depth
    lie on the support ``plane`` (None: there is none) or behind both ends by more than the jump.
    ``main_at``, ``others``: :func:`pixels_of`.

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
    background = z > (ends + depth_jump(ends, config))[line_of]
    if plane is not None:
        background |= plane.holds(between[:, 0] + origin[0], between[:, 1] + origin[1])
    seen = z > 0
    count = np.bincount(line_of, weights=seen, minlength=len(apart))
    behind = np.bincount(line_of, weights=background & seen, minlength=len(apart))
    with np.errstate(invalid="ignore"):
        return {label for label, many in zip(apart, (behind / count > 0.5).tolist()) if many}


def rim_surfaces(depth_m: np.ndarray, labels: np.ndarray, main_at: np.ndarray, others: dict[int, np.ndarray],
                 edges: tuple[np.ndarray, np.ndarray], mask: np.ndarray, outside: np.ndarray, diameter_m: float,
                 config: CleanConfig) -> set[int]:
    """Labels of the surfaces that touch the main one and are thin, behind it where they touch,
    more than ``rim_gap`` diameters behind it by their median depth, and go on without a depth
    edge into ``outside`` (H, W) bool, what is known not to be the object (the ``rim`` rule).
    ``main_at``, ``others``: :func:`pixels_of`; ``edges``: :func:`neighbour_pairs` of the main
    surface and the others."""
    z, size = depth_m.ravel(), labels.max() + 1
    at_main, at_other = edges
    beside = labels.ravel()[at_other]
    farther = np.bincount(beside, weights=z[at_other] > z[at_main], minlength=size)
    behind = farther > 0.5 * np.bincount(beside, minlength=size)
    at_surface, at_outside = neighbour_pairs(labels >= 0, outside)
    smooth = same_surface(z[at_surface], z[at_outside], config)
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


def far_from_main(points: np.ndarray, main_at: np.ndarray, kept: np.ndarray, distance_m: float) -> np.ndarray:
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
    far.ravel()[at] = lengths(*(c - m for c, m in zip(coords, centre))) > distance_m
    return far
