"""Z-depth of many triangle meshes in one pass, each alone in its own pixel window.

VSD renders two meshes per scored pose (the estimate and the ground truth) and the visibility
fractions one per ground-truth instance; a YCB-V mesh has ~16k triangles, most of them smaller
than a pixel. :func:`model.data.depth_render.render` renders one scene per call, with normals,
instance ids and a silhouette canvas three times the image: ~0.1 s a mesh. Here the layers of a
call share one pass, triangles grouped by the shape of their pixel box so that each group is one
vectorised (triangles × box pixels) grid, inside the layer's window only, back faces of closed
meshes skipped: ~10 ms a YCB-V mesh at 640 × 480.

The pixel convention is :mod:`model.data.depth_render`'s (and ``K``'s): pixel (column u, row v)
has its centre at (u, v), and a triangle covers a pixel when that centre lies inside its
projection, edges included. The depth there is exact for the triangle's plane: 1/z is affine in
screen space. No clipping: a triangle with a vertex closer than ``near`` is left out, which
only changes poses that put the object through the camera plane, wrong poses in any case.

Example:
    >>> vertices = np.array([[-1.0, -1.0, 10.0], [1.0, -1.0, 10.0], [0.0, 1.0, 10.0]])
    >>> K = np.array([[2.0, 0, 2], [0, 2.0, 2], [0, 0, 1]])
    >>> render_depths(vertices, np.array([[0, 1, 2]]), np.array([0]), np.array([[0, 0, 5, 5]]), K, near=1.0)[0][2]
    array([ 0.,  0., 10.,  0.,  0.], dtype=float32)
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# A pixel centre on an edge shared by two triangles must be claimed by at least one of them;
# the tolerance lets both claim it (the depth test then picks one), so there are no cracks. The
# barycentric weights are computed in float32 (half the memory traffic of the per-pixel work,
# which is most of the cost): 1e-5 is far above their rounding (~1e-7 for a triangle of a few
# pixels) and far below a pixel.
_INSIDE_TOL = 1e-5
# Candidate (triangle, pixel) pairs evaluated at once: ~12 arrays of this length are alive
# together, so 2M keeps a pass under ~150 MB.
_CHUNK = 2_000_000


def window_of(points: np.ndarray, K: np.ndarray, bounds: Sequence[int], near: float = 10.0) -> np.ndarray:
    """The pixel window ``[x0, y0, x1, y1)`` within ``bounds`` (the same form: the image
    ``(0, 0, W, H)``, or a larger canvas) that holds the projection of every point of
    ``points (M, 3)`` (camera frame) at z >= near. ``-> (4,) int64``; empty (x1 <= x0 or
    y1 <= y0) where nothing projects inside the bounds."""
    points = np.asarray(points, dtype=np.float64)
    front = points[points[:, 2] >= near]
    x0, y0, x1, y1 = (int(b) for b in bounds)
    if len(front) == 0:
        return np.array([x0, y0, x0, y0], dtype=np.int64)
    proj = front @ np.asarray(K, dtype=np.float64).T
    u, v = proj[:, 0] / proj[:, 2], proj[:, 1] / proj[:, 2]
    box = np.array([np.floor(u.min()), np.floor(v.min()), np.ceil(u.max()) + 1, np.ceil(v.max()) + 1])
    return np.clip(box, [x0, y0, x0, y0], [x1, y1, x1, y1]).astype(np.int64)


def render_depths(
    vertices: np.ndarray, faces: np.ndarray, layer: np.ndarray, windows: np.ndarray, K: np.ndarray,
    near: float = 10.0, closed: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Z-depth of each layer's triangles, drawn alone into that layer's window.

    vertices: (N, 3) camera frame, every layer's posed mesh stacked (any length unit; ``near`` is
    in it); faces: (T, 3) int indices into vertices; layer: (T,) int, the layer each face draws
    into; windows: (L, 4) int ``[x0, y0, x1, y1)`` in pixels, which may reach outside the image
    (a larger canvas); K: (3, 3). closed: (T,) bool, True for faces of a closed mesh wound
    outwards: their back faces are skipped, since a ray into a closed mesh enters through a front
    face first; None draws every face.
    Returns L float32 arrays ``(y1 - y0, x1 - x0)`` of the nearest depth, 0 where nothing is.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    layer = np.asarray(layer, dtype=np.int64)
    windows = np.asarray(windows, dtype=np.int64).reshape(-1, 4)
    K = np.asarray(K, dtype=np.float64)
    sizes = np.maximum(windows[:, 2:] - windows[:, :2], 0)  # (L, 2): width, height
    offsets = np.concatenate([[0], np.cumsum(sizes[:, 0] * sizes[:, 1])])
    buffer = np.full(int(offsets[-1]), np.inf)
    if len(faces):
        _draw(vertices, faces, layer, windows, sizes, offsets, K, near, closed, buffer)
    buffer[np.isinf(buffer)] = 0.0
    buffer = buffer.astype(np.float32)
    return [buffer[offsets[i]:offsets[i + 1]].reshape(sizes[i, 1], sizes[i, 0]) for i in range(len(windows))]


def _draw(vertices, faces, layer, windows, sizes, offsets, K, near, closed, buffer) -> None:
    """Keep the nearest depth of every covered pixel in ``buffer`` (the layers' windows, flat)."""
    z = vertices[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # vertices behind the camera: never used
        proj = vertices @ K.T
        uv = proj[:, :2] / proj[:, 2:3]
        inv_z = 1.0 / z
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ua, ub, uc = uv[a, 0], uv[b, 0], uv[c, 0]
    va, vb, vc = uv[a, 1], uv[b, 1], uv[c, 1]
    with np.errstate(invalid="ignore"):
        du_b, dv_b, du_c, dv_c = ub - ua, vb - va, uc - ua, vc - va
        area2 = du_b * dv_c - dv_b * du_c
        live = (np.minimum(np.minimum(z[a], z[b]), z[c]) >= near) & (np.abs(area2) > 1e-12)
    if closed is not None:
        # With z > 0 the screen-space area has the sign of a . ((b - a) x (c - a)), which is
        # negative where an outward normal faces the camera at the origin.
        live &= ~np.asarray(closed, dtype=bool) | (area2 < 0)
    # Half the faces of a closed mesh face away: drop them before the per-face work below.
    keep = np.flatnonzero(live)
    a, b, c, layer = a[keep], b[keep], c[keep], layer[keep]
    ua, ub, uc, va, vb, vc = ua[keep], ub[keep], uc[keep], va[keep], vb[keep], vc[keep]
    du_b, dv_b, du_c, dv_c, area2 = du_b[keep], dv_b[keep], du_c[keep], dv_c[keep], area2[keep]
    win = windows[layer]
    lo_u = np.maximum(np.ceil(np.minimum(np.minimum(ua, ub), uc)), win[:, 0])
    hi_u = np.minimum(np.floor(np.maximum(np.maximum(ua, ub), uc)), win[:, 2] - 1)
    lo_v = np.maximum(np.ceil(np.minimum(np.minimum(va, vb), vc)), win[:, 1])
    hi_v = np.minimum(np.floor(np.maximum(np.maximum(va, vb), vc)), win[:, 3] - 1)
    idx = np.flatnonzero((hi_u >= lo_u) & (hi_v >= lo_v))  # a box holding at least one pixel centre
    if len(idx) == 0:
        return
    span_u = (hi_u[idx] - lo_u[idx]).astype(np.int64) + 1
    span_v = (hi_v[idx] - lo_v[idx]).astype(np.int64) + 1
    # Triangles with the same candidate box shape form one (n, span_v * span_u) grid, so that
    # their per-triangle constants broadcast instead of being gathered per pixel.
    shape_key = span_u * (1 << 32) + span_v
    order = np.argsort(shape_key, kind="stable")
    idx, shape_key = idx[order], shape_key[order]
    span_u, span_v = span_u[order], span_v[order]
    cuts = np.flatnonzero(np.diff(shape_key)) + 1
    inv = 1.0 / area2[idx]
    f32 = np.float32
    # p = a + beta (b - a) + gamma (c - a); beta, gamma and 1/z are affine in p - a.
    beta_u, beta_v = (dv_c[idx] * inv).astype(f32), (-du_c[idx] * inv).astype(f32)
    gamma_u, gamma_v = (-dv_b[idx] * inv).astype(f32), (du_b[idx] * inv).astype(f32)
    iz_a = inv_z[a[idx]]
    iz_b, iz_c = inv_z[b[idx]] - iz_a, inv_z[c[idx]] - iz_a
    # The box's first pixel relative to vertex a, and its index in the flat buffer.
    off_u, off_v = (lo_u[idx] - ua[idx]).astype(f32), (lo_v[idx] - va[idx]).astype(f32)
    lyr = layer[idx]
    stride = sizes[lyr, 0]
    first = (offsets[:-1][lyr] + (lo_v[idx].astype(np.int64) - windows[lyr, 1]) * stride
             + lo_u[idx].astype(np.int64) - windows[lyr, 0])
    pixels, depths = [], []
    for start, stop in zip(np.r_[0, cuts], np.r_[cuts, len(idx)]):
        su, sv = int(span_u[start]), int(span_v[start])
        step = max(1, _CHUNK // (su * sv))
        dx = np.tile(np.arange(su, dtype=f32), sv)
        dy = np.repeat(np.arange(sv, dtype=f32), su)
        for s0 in range(start, stop, step):
            g = slice(s0, min(stop, s0 + step))
            du = off_u[g, None] + dx
            dv = off_v[g, None] + dy
            beta = beta_u[g, None] * du + beta_v[g, None] * dv
            gamma = gamma_u[g, None] * du + gamma_v[g, None] * dv
            inside = (beta >= -_INSIDE_TOL) & (gamma >= -_INSIDE_TOL) & (beta + gamma <= 1.0 + _INSIDE_TOL)
            rows, cols = np.nonzero(inside)
            if len(rows) == 0:
                continue
            b_in, g_in = beta[rows, cols], gamma[rows, cols]
            iz = iz_a[g][rows] + b_in * iz_b[g][rows] + g_in * iz_c[g][rows]
            local = dy[cols].astype(np.int64) * stride[g][rows] + dx[cols].astype(np.int64)
            pixels.append(first[g][rows] + local)
            depths.append(1.0 / iz)
    if pixels:
        np.minimum.at(buffer, np.concatenate(pixels), np.concatenate(depths))
