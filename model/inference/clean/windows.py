"""Pixel windows of a mask: its box, each pixel's neighbourhood, dilation and window extremes by
runs, and 4-neighbour pairs. All on (H, W) arrays, in numpy without scipy's float filters."""
from __future__ import annotations

import numpy as np


def bbox_window(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """model.data.masks.bbox_window, from the rows and columns that hold a pixel: np.nonzero over a
    whole image costs more than cleaning a small object's window."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (slice(max(rows[0] - pad, 0), min(rows[-1] + pad + 1, mask.shape[0])),
            slice(max(cols[0] - pad, 0), min(cols[-1] + pad + 1, mask.shape[1])))


def window_values(a: np.ndarray, radius: int, at: np.ndarray, fill) -> np.ndarray:
    """(K, (2 radius + 1)²): the values of ``a`` (H, W) in the window of each flat pixel index
    ``at`` (K,), row by row, with ``fill`` beyond the image."""
    h, w = a.shape
    offsets = np.arange(-radius, radius + 1)
    rows = (at // w)[:, None, None] + offsets[:, None]
    cols = (at % w)[:, None, None] + offsets
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    values = np.take(a, np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1))
    return np.where(inside, values, fill).reshape(len(at), len(offsets) ** 2)


def grow(mask: np.ndarray, px: int) -> np.ndarray:
    """model.data.masks.grow: dilation of ``mask`` (H, W) bool by a (2 px + 1)² square, by runs of
    ORs (scipy's filters work in float, at several times the cost)."""
    return window_extreme(mask, px, False, np.maximum)[0]


def window_extreme(a: np.ndarray, radius: int, fill, *extremes: np.ufunc) -> tuple[np.ndarray, ...]:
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


def neighbour_pairs(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
