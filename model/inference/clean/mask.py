"""``clean_mask``: the rules of :mod:`model.inference.clean`, in order, on the window of the image
they look at; ``observed_cloud``: the points the model sees."""
from __future__ import annotations

import numpy as np

from model.data.pointcloud import CameraIntrinsics, backproject
from model.inference.clean.config import RULES, CleanConfig, CleanResult
from model.inference.clean.geometry import axis_rays, point_map
from model.inference.clean.plane import going_on, support_plane
from model.inference.clean.rules import beyond_background, close_to, far_from_main, pixels_of, rim_surfaces
from model.inference.clean.surfaces import label_surfaces
from model.inference.clean.windows import bbox_window, neighbour_pairs


def clean_mask(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics, diameter_m: float,
               config: CleanConfig = CleanConfig()) -> CleanResult:
    """Apply the rules of :mod:`model.inference.clean` to ``mask (H, W)`` bool over ``depth_m (H, W)``
    metres (0: none)."""
    if not mask.any():
        return CleanResult(mask=np.zeros(mask.shape, dtype=bool), valid=0, dropped=dict.fromkeys(RULES, 0))
    # Every rule looks at most plane_ring_px[1] pixels beyond the mask: work on that window.
    rows, cols = bbox_window(mask, config.plane_ring_px[1] + 1)
    camera = CameraIntrinsics(intrinsics.fx, intrinsics.fy, intrinsics.cx - cols.start, intrinsics.cy - rows.start,
                              cols.stop - cols.start, rows.stop - rows.start)
    result = _clean_window(np.asarray(depth_m)[rows, cols].astype(np.float64), mask[rows, cols], camera,
                           diameter_m, config)
    full = np.zeros(mask.shape, dtype=bool)
    full[rows, cols] = result.mask
    result.mask = full
    return result


def observed_cloud(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics, diameter_m: float,
                   config: CleanConfig | None) -> np.ndarray:
    """The masked points (P, 3) m that the model sees: back-projected after ``clean_mask``, or
    straight when ``config`` is None; empty when nothing is left."""
    if config is not None:
        mask = clean_mask(depth_m, mask, intrinsics, diameter_m, config).mask
    return backproject(depth_m, mask, intrinsics)


def _clean_window(depth_m: np.ndarray, mask: np.ndarray, intrinsics: CameraIntrinsics, diameter_m: float,
                  config: CleanConfig) -> CleanResult:
    """:func:`clean_mask` on the window ``depth_m``, ``mask`` (h, w) that holds every pixel the rules
    look at; ``intrinsics``: the window's camera."""
    rays = axis_rays(intrinsics)
    # Only the plane's ring reaches far beyond the mask; every other rule looks at most a pixel
    # beyond it, so they work on the mask's box grown by one.
    box = bbox_window(mask, 1)
    origin = (box[0].start, box[1].start)
    plane = support_plane(depth_m, mask, rays, box, config)
    window = mask.shape
    depth_m, mask = depth_m[box], mask[box]
    points = point_map(depth_m, rays[0][box[1]], rays[1][box[0]])
    valid = mask & (depth_m > 0)
    result = CleanResult(mask=valid.copy(), valid=np.count_nonzero(valid))

    on_plane = going_on(plane, mask, valid, origin) if plane is not None else np.zeros_like(valid)
    result.dropped["plane"] = np.count_nonzero(on_plane)
    result.mask &= ~on_plane

    labels, main = label_surfaces(depth_m, result.mask, config)
    flying = result.mask & (labels < 0)
    result.dropped["flying"] = np.count_nonzero(flying)
    kept = result.mask & ~flying
    if main >= 0:
        # Surfaces touching the main one, or within ``attached_m`` of it in space, are the object's
        # own parts (a mug's handle) as often as not: they stay.
        # 4-neighbour pairs of a main-surface pixel and another surface's (across a depth edge)
        at_main, at_other = neighbour_pairs(labels == main, (labels >= 0) & (labels != main))
        touching = set(np.unique(labels.ravel()[at_other]).tolist())
        main_at, others = pixels_of(labels, main)
        attached = close_to(points, main_at, others, config.attached_m, known=touching)
        apart = beyond_background(depth_m, labels, main_at, others, plane, attached, origin, config)
        drop = (np.isin(labels, list(apart)) if apart else np.zeros_like(kept)) & kept
        result.dropped["discontinuity"] = np.count_nonzero(drop)
        kept &= ~drop
        known_background = (~mask | on_plane) & (depth_m > 0)
        rims = rim_surfaces(depth_m, labels, main_at, others, (at_main, at_other), mask, known_background,
                            diameter_m, config)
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
            far = far_from_main(points, main_at, kept, config.diameter_margin * diameter_m)
            result.dropped["diameter"] = np.count_nonzero(far)
            kept &= ~far
    for rule in RULES:
        result.dropped.setdefault(rule, 0)
    result.mask = np.zeros(window, dtype=bool)
    result.mask[box] = kept
    return result
