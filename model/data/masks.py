"""Segmentation masks as a segmenter delivers them: grown, shrunk, ragged, holed, with a blob of
background or of a neighbour, or with a piece of the object missing.

Two uses: ``corrupt_mask`` draws a random segmenter-like error per training target, so that the
network expects imperfect masks; ``perturb_mask`` applies one named error of a given size, which
``particlepose evaluate --mask-noise KIND=PX`` uses to measure robustness to it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt, gaussian_filter, maximum_filter, minimum_filter

MASK_NOISE_KINDS = ("dilate", "erode", "jitter")


@dataclass(frozen=True)
class MaskNoise:
    """One named mask error: ``kind`` in MASK_NOISE_KINDS, ``px`` its size in pixels.

    dilate / erode: grow or shrink by ``px`` (a (2 px + 1)² square, as a 9 × 9 kernel is 4 px);
    jitter: move the boundary in and out by up to ``px``, varying along it (a ragged outline)."""

    kind: str
    px: int

    def __post_init__(self) -> None:
        if self.kind not in MASK_NOISE_KINDS:
            raise ValueError(f"mask noise kind must be one of {MASK_NOISE_KINDS}, got {self.kind!r}")
        if self.px < 0:
            raise ValueError(f"mask noise size must be ≥ 0 px, got {self.px}")

    @classmethod
    def parse(cls, text: str) -> MaskNoise:
        """From ``KIND=PX``, e.g. ``dilate=4``."""
        kind, sep, px = text.partition("=")
        if not sep:
            raise ValueError(f"mask noise must be KIND=PX (kinds {', '.join(MASK_NOISE_KINDS)}), got {text!r}")
        try:
            size = int(px)
        except ValueError:
            raise ValueError(f"mask noise size must be an integer number of pixels, got {px!r}") from None
        return cls(kind.strip(), size)


# A square structuring element is separable, so min/max filters do it in O(1) per pixel.
def grow(mask: np.ndarray, px: int) -> np.ndarray:
    """Dilation by a (2 px + 1)² square."""
    return maximum_filter(mask, size=2 * px + 1, mode="constant", cval=0) if px > 0 else mask.copy()


def shrink(mask: np.ndarray, px: int) -> np.ndarray:
    """Erosion by a (2 px + 1)² square; the image border does not erode."""
    return minimum_filter(mask, size=2 * px + 1, mode="constant", cval=1) if px > 0 else mask.copy()


def jitter(mask: np.ndarray, px: int, rng: np.random.Generator, scale_px: float = 6.0) -> np.ndarray:
    """The boundary moved in or out by up to ``px`` pixels, by a smooth random amount along it."""
    if px <= 0:
        return mask.copy()
    grown, shrunk = grow(mask, px), shrink(mask, px)
    field = gaussian_filter(rng.standard_normal(mask.shape), scale_px)
    field = np.clip(field / max(float(field.std()), 1e-12), -1.0, 1.0)
    outside = distance_transform_edt(~mask)
    inside = distance_transform_edt(mask)
    signed = np.where(mask, inside, 1.0 - outside)  # > 0.5 inside, in px from the boundary
    return np.where(grown & ~shrunk, signed + px * field > 0.5, mask)


def bbox_window(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """Row and column slices of ``mask``'s bounding box grown by ``pad`` pixels, clipped to the image;
    ``mask`` must have a pixel set."""
    rows, cols = np.nonzero(mask)
    return (slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, mask.shape[0])),
            slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, mask.shape[1])))


def perturb_mask(mask: np.ndarray, noise: MaskNoise, rng: np.random.Generator) -> np.ndarray:
    """(H, W) bool: ``mask`` with ``noise`` applied."""
    if noise.kind == "dilate":
        return grow(mask, noise.px)
    if noise.kind == "erode":
        return shrink(mask, noise.px)
    return jitter(mask, noise.px, rng)


def _blob(shape: tuple[int, int], centre: tuple[int, int], radius: float, rng: np.random.Generator) -> np.ndarray:
    rows, cols = np.ogrid[: shape[0], : shape[1]]
    stretch = rng.uniform(0.5, 1.5, 2)
    return ((rows - centre[0]) / stretch[0]) ** 2 + ((cols - centre[1]) / stretch[1]) ** 2 <= radius ** 2


def _boundary_pixel(mask: np.ndarray, rng: np.random.Generator) -> tuple[int, int] | None:
    ring = mask & ~shrink(mask, 1)
    rows, cols = np.nonzero(ring)
    if len(rows) == 0:
        return None
    i = int(rng.integers(len(rows)))
    return int(rows[i]), int(cols[i])


def corrupt_mask(mask: np.ndarray, rng: np.random.Generator, neighbours: np.ndarray | None = None,
                 clean_fraction: float = 0.15) -> np.ndarray:
    """(H, W) bool: a segmenter-like version of ``mask`` (H, W) bool, drawn at random.

    With probability ``clean_fraction`` the mask is returned as it is. Otherwise: a dilation or
    erosion by 0–6 px, then each with its own chance a ragged boundary, holes, a blob of
    background at the boundary, a blob of a neighbouring object (``neighbours``: (H, W) bool of
    the other objects' visible pixels), and a missed fragment of the object."""
    if rng.random() < clean_fraction or not mask.any():
        return mask.copy()
    radius = max(2.0, float(np.sqrt(mask.sum() / np.pi)))  # the mask's equivalent-disc radius, px
    # No error reaches farther than 6 px of growth, 4 of jitter and a blob of 0.75 radius beyond the
    # mask: work on that window.
    window = bbox_window(mask, int(np.ceil(11 + 0.75 * radius)))
    out = np.zeros(mask.shape, dtype=bool)
    out[window] = _corrupt_window(mask[window], radius, rng, None if neighbours is None else neighbours[window])
    return out


def _corrupt_window(mask: np.ndarray, radius: float, rng: np.random.Generator,
                    neighbours: np.ndarray | None) -> np.ndarray:
    px = int(rng.integers(0, 7))
    out = grow(mask, px) if rng.random() < 0.6 else shrink(mask, px)
    if not out.any():
        out = mask.copy()
    if rng.random() < 0.4:
        out = jitter(out, int(rng.integers(1, 5)), rng)
    if rng.random() < 0.2:
        for _ in range(int(rng.integers(1, 4))):
            rows, cols = np.nonzero(out)
            if len(rows) == 0:  # a small mask the earlier errors took away
                break
            i = int(rng.integers(len(rows)))
            out &= ~_blob(mask.shape, (rows[i], cols[i]), rng.uniform(0.05, 0.15) * radius, rng)
    if rng.random() < 0.25:
        at = _boundary_pixel(out, rng)
        if at is not None:
            out |= _blob(mask.shape, at, rng.uniform(0.1, 0.4) * radius, rng) & ~mask
    if neighbours is not None and neighbours.any() and rng.random() < 0.25:
        touching = neighbours & grow(out, 3)
        if touching.any():
            rows, cols = np.nonzero(touching)
            i = int(rng.integers(len(rows)))
            out |= _blob(mask.shape, (rows[i], cols[i]), rng.uniform(0.1, 0.5) * radius, rng) & neighbours
    if rng.random() < 0.2:
        at = _boundary_pixel(out, rng)
        if at is not None:
            cut = out & ~_blob(mask.shape, at, rng.uniform(0.2, 0.5) * radius, rng)
            if cut.sum() > 0.3 * out.sum():
                out = cut
    return out if out.any() else mask.copy()
