"""Segmentation masks as a segmenter delivers them: grown, shrunk, ragged, holed, with a blob of
background or of a neighbour, or with a piece of the object missing.

Two uses: ``corrupt_mask`` draws a random segmenter-like error per training target, so that the
network expects imperfect masks; ``perturb_mask`` applies one named error of a given size, which
``particlepose evaluate --mask-noise KIND=PX`` uses to measure robustness to it. The kinds
``bleed``, ``cut`` and ``instance`` are the errors of a learned segmenter, which reads the scene
rather than growing or shrinking the outline: it spills onto what touches the object, misses a
piece where a neighbour hides it, or takes a neighbouring instance for part of the object. They
need the frame's other objects (``others``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt, gaussian_filter, maximum_filter, minimum_filter

MASK_NOISE_KINDS = ("dilate", "erode", "jitter", "bleed", "cut", "instance")


@dataclass(frozen=True)
class MaskNoise:
    """One named mask error: ``kind`` in MASK_NOISE_KINDS, ``px`` its size in pixels, ``share``
    the share of the object's pixels it takes (``cut`` only).

    dilate / erode: grow or shrink by ``px`` (a (2 px + 1)² square, as a 9 × 9 kernel is 4 px);
    jitter: move the boundary in and out by up to ``px``, varying along it (a ragged outline);
    bleed: grow by ``px`` onto the nearest other object within reach, else onto what lies below
    the object in the image (its support), nowhere else; cut: take away ``share`` of the object's
    pixels as one piece, on the side facing the nearest other object (else a random side);
    instance: the nearest other object's mask merged in."""

    kind: str
    px: int = 0
    share: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in MASK_NOISE_KINDS:
            raise ValueError(f"mask noise kind must be one of {MASK_NOISE_KINDS}, got {self.kind!r}")
        if self.px < 0:
            raise ValueError(f"mask noise size must be ≥ 0 px, got {self.px}")
        if not 0.0 <= self.share < 1.0:
            raise ValueError(f"mask noise cut must take a share in [0, 1) of the object's pixels, got {self.share}")

    @classmethod
    def parse(cls, text: str) -> MaskNoise:
        """From ``KIND=PX`` (``dilate=4``, ``bleed=8``), ``cut=SHARE`` (``cut=0.2``) or ``instance``."""
        kind, sep, size = (part.strip() for part in text.partition("="))
        if kind == "instance":
            if sep:
                raise ValueError(f"mask noise 'instance' takes no size, got {text!r}")
            return cls(kind)
        if not sep:
            raise ValueError(f"mask noise must be KIND=PX, cut=SHARE or instance (kinds {', '.join(MASK_NOISE_KINDS)}), "
                             f"got {text!r}")
        if kind == "cut":
            try:
                return cls(kind, share=float(size))
            except ValueError as e:
                raise ValueError(f"mask noise cut: {e}" if "share" in str(e) else
                                 f"mask noise cut must be a share such as 0.2, got {size!r}") from None
        try:
            px = int(size)
        except ValueError:
            raise ValueError(f"mask noise size must be an integer number of pixels, got {size!r}") from None
        return cls(kind, px)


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


def perturb_mask(mask: np.ndarray, noise: MaskNoise, rng: np.random.Generator,
                 others: list[np.ndarray] = ()) -> np.ndarray:
    """(H, W) bool: ``mask`` with ``noise`` applied; ``others`` the visible masks (H, W) bool of
    the frame's other objects, which ``bleed``, ``cut`` and ``instance`` read."""
    if noise.kind == "dilate":
        return grow(mask, noise.px)
    if noise.kind == "erode":
        return shrink(mask, noise.px)
    if noise.kind == "jitter":
        return jitter(mask, noise.px, rng)
    neighbour = nearest_other(mask, others)
    if noise.kind == "bleed":
        return bleed(mask, noise.px, neighbour)
    if noise.kind == "cut":
        return cut(mask, noise.share, neighbour, rng)
    return mask | neighbour if neighbour is not None else mask.copy()


def nearest_other(mask: np.ndarray, others: list[np.ndarray]) -> np.ndarray | None:
    """The one of ``others`` (H, W) bool nearest to ``mask`` (the fewest pixels between their
    outlines), or None where there are none or ``mask`` is empty."""
    others = [o for o in others if o.any()]
    if not others or not mask.any():
        return None
    distance = distance_transform_edt(~mask)
    return min(others, key=lambda o: float(distance[o].min()))


def bleed(mask: np.ndarray, px: int, neighbour: np.ndarray | None) -> np.ndarray:
    """``mask`` grown by ``px`` onto ``neighbour`` where it lies within reach, else onto the ring's
    part below the object's centre row (where its support shows in an upright view)."""
    ring = grow(mask, px) & ~mask
    if neighbour is not None and (ring & neighbour).any():
        return mask | (ring & neighbour)
    rows = np.nonzero(mask)[0]
    below = np.arange(mask.shape[0])[:, None] > rows.mean() if len(rows) else np.zeros_like(mask)
    return mask | (ring & below)


def cut(mask: np.ndarray, share: float, neighbour: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
    """``mask`` without the ``share`` of its pixels farthest along the direction from its centroid
    to ``neighbour``'s (a random direction without one): one piece, on the side the neighbour
    would hide. The mask keeps at least one pixel."""
    rows, cols = np.nonzero(mask)
    if len(rows) < 2 or share <= 0:
        return mask.copy()
    centre = np.array([rows.mean(), cols.mean()])
    if neighbour is not None:
        towards = np.array(np.nonzero(neighbour)).mean(1) - centre
    else:
        angle = rng.uniform(0.0, 2 * np.pi)
        towards = np.array([np.sin(angle), np.cos(angle)])
    along = (np.stack([rows, cols], 1) - centre) @ towards
    lost = np.argsort(along)[len(rows) - min(int(round(share * len(rows))), len(rows) - 1):]
    out = mask.copy()
    out[rows[lost], cols[lost]] = False
    return out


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


@dataclass(frozen=True)
class BoxNoise:
    """A 2D detector's error on a box: its width and height each scaled by up to ``scale`` of
    themselves (uniform in ``[1 - scale, 1 + scale]``), and its centre shifted by up to ``shift``
    of its width and height (uniform in ``[-shift, shift]`` each)."""

    scale: float = 0.0
    shift: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.scale < 1.0 or not 0.0 <= self.shift < 1.0:
            raise ValueError(f"box noise scale and shift must be in [0, 1), got {self.scale}, {self.shift}")

    @classmethod
    def parse(cls, text: str) -> BoxNoise:
        """From ``scale=F,shift=F`` (either may be left out)."""
        values = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            name, sep, value = (x.strip() for x in part.partition("="))
            if not sep or name not in ("scale", "shift"):
                raise ValueError(f"box noise must be scale=F,shift=F, got {text!r}")
            try:
                values[name] = float(value)
            except ValueError:
                raise ValueError(f"box noise {name} must be a number, got {value!r}") from None
        return cls(**values)


def noisy_box(box: tuple[float, float, float, float], noise: BoxNoise,
              rng: np.random.Generator) -> tuple[float, float, float, float]:
    """``box`` (``x, y, w, h``) with a detector's error drawn from ``noise``: the same centre moved
    and the size scaled (:class:`BoxNoise`)."""
    x, y, w, h = box
    sw, sh = rng.uniform(1.0 - noise.scale, 1.0 + noise.scale, 2)
    dx, dy = rng.uniform(-noise.shift, noise.shift, 2)
    cx, cy = x + w / 2 + dx * w, y + h / 2 + dy * h
    return cx - sw * w / 2, cy - sh * h / 2, sw * w, sh * h
