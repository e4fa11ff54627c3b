"""Overlay images: the depth image with each object's selected pose drawn on it, as the projected
edges of its bounding box and its axes (x red, y green, z blue), or as the outline of the
object's silhouette at that pose."""
from __future__ import annotations

import itertools

import numpy as np
from PIL import Image, ImageDraw

from client.types import Hypothesis, Intrinsics, ObjectInfo

_BOX_COLOURS = ((255, 210, 0), (0, 220, 255), (255, 80, 200), (120, 255, 80))
_AXIS_COLOURS = ((255, 40, 40), (40, 255, 40), (60, 120, 255))


def depth_image(depth_m: np.ndarray) -> Image.Image:
    """Depth as greyscale RGB, near bright, far dark, no measurement black."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    valid = depth_m > 0
    grey = np.zeros(depth_m.shape, dtype=np.uint8)
    if valid.any():
        near, far = np.percentile(depth_m[valid], [1, 99])
        span = max(far - near, 1e-6)
        grey[valid] = (255 - 205 * np.clip((depth_m[valid] - near) / span, 0, 1)).astype(np.uint8)
    return Image.fromarray(np.stack([grey] * 3, axis=-1), mode="RGB")


def _project(points: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame points (N, 3) -> pixels (N, 2); NaN for points behind the camera."""
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intrinsics.fx * points[:, 0] / z + intrinsics.cx, intrinsics.fy * points[:, 1] / z + intrinsics.cy], 1)
    uv[z <= 1e-6] = np.nan
    return uv


def draw_overlay(depth_m: np.ndarray, intrinsics: Intrinsics,
                 poses: list[tuple[ObjectInfo, Hypothesis]]) -> Image.Image:
    """The depth image with every ``(object, hypothesis)`` drawn at the hypothesis's pose."""
    image = depth_image(depth_m)
    draw = ImageDraw.Draw(image)
    for index, (info, hyp) in enumerate(poses):
        corners = np.array(list(itertools.product(*[(lo, lo + size) for lo, size in zip(info.bbox_min, info.bbox_size)])))
        uv = _project(corners @ hyp.R.T + hyp.t, intrinsics)
        colour = _BOX_COLOURS[index % len(_BOX_COLOURS)]
        for a, b in itertools.combinations(range(8), 2):
            # Corners are the 8 (x, y, z) choices: an edge joins two that differ in one axis.
            if bin(a ^ b).count("1") == 1 and not np.isnan(uv[[a, b]]).any():
                draw.line([tuple(uv[a]), tuple(uv[b])], fill=colour, width=2)
        length = 0.5 * float(np.max(info.bbox_size))
        axes = _project(np.vstack([np.zeros(3), length * np.eye(3)]) @ hyp.R.T + hyp.t, intrinsics)
        for axis in range(3):
            if not np.isnan(axes[[0, axis + 1]]).any():
                draw.line([tuple(axes[0]), tuple(axes[axis + 1])], fill=_AXIS_COLOURS[axis], width=2)
    return image


def draw_outlines(image: Image.Image, silhouettes: list[tuple[np.ndarray, tuple[int, int, int]]],
                  width: int = 2) -> Image.Image:
    """``image`` with the outline of each ``(silhouette (H, W) bool, colour)`` drawn on it: the
    silhouette's pixels within ``width`` pixels of its border."""
    pixels = np.array(image)
    for mask, colour in silhouettes:
        inner = np.asarray(mask, dtype=bool)
        for _ in range(width):  # erode by one pixel (4-neighbourhood) per pass
            shrunk = inner.copy()
            shrunk[1:] &= inner[:-1]
            shrunk[:-1] &= inner[1:]
            shrunk[:, 1:] &= inner[:, :-1]
            shrunk[:, :-1] &= inner[:, 1:]
            inner = shrunk
        pixels[np.asarray(mask, dtype=bool) & ~inner] = colour
    return Image.fromarray(pixels)
